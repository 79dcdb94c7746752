"""Generates the Python gRPC stubs of ``proto/stance/v1/stance.proto`` into ``src/stance/v1``
(committed), or with ``--check`` verifies the committed ones match the proto (CI runs it)."""

from __future__ import annotations

import argparse
import filecmp
import sys
import tempfile
from pathlib import Path

from grpc_tools import protoc

HERE = Path(__file__).resolve().parent
PROTO_ROOT = HERE.parent.parent / "proto"
PROTO = "stance/v1/stance.proto"
FILES = ("stance_pb2.py", "stance_pb2.pyi", "stance_pb2_grpc.py")


def generate(out: Path) -> None:
    include = Path(protoc.__file__).parent / "_proto"
    args = [
        "protoc",
        f"-I{PROTO_ROOT}",
        f"-I{include}",
        f"--python_out={out}",
        f"--pyi_out={out}",
        f"--grpc_python_out={out}",
        PROTO,
    ]
    if protoc.main(args) != 0:
        raise SystemExit("protoc failed")
    init = out / "stance" / "v1" / "__init__.py"
    init.write_text('"""Generated stubs of stance.v1 (proto/stance/v1/stance.proto)."""\n')


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--check", action="store_true", help="fail if the stubs are stale")
    args = parser.parse_args()
    target = HERE / "src"
    if not args.check:
        generate(target)
        print(f"wrote {target / 'stance' / 'v1'}")
        return
    with tempfile.TemporaryDirectory() as tmp:
        generate(Path(tmp))
        stale = [
            name
            for name in (*FILES, "__init__.py")
            if not (target / "stance" / "v1" / name).exists()
            or not filecmp.cmp(
                Path(tmp) / "stance" / "v1" / name, target / "stance" / "v1" / name, shallow=False
            )
        ]
    if stale:
        sys.exit(
            f"stale gRPC stubs {stale}: run `python clients/python/generate_stubs.py` and commit"
        )
    print("gRPC stubs match proto/stance/v1/stance.proto")


if __name__ == "__main__":
    main()
