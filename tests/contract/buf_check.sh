#!/usr/bin/env bash
# buf lint and buf breaking on proto/ against the released baseline (proto/baseline/).
# Installs buf from the npm registry (@bufbuild/buf ships the binary) into target/buf.
set -euo pipefail
cd "$(dirname "$0")/../.."
buf="target/buf/node_modules/.bin/buf"
if [ ! -x "$buf" ]; then
  npm install --silent --no-audit --no-fund --prefix target/buf @bufbuild/buf@1.76.0
fi
"$buf" lint proto
"$buf" breaking proto --against proto/baseline/stance-v1.binpb
echo "buf: lint clean, no breaking change against proto/baseline/stance-v1.binpb"
