# buf configuration of the stance.v1 contract. `buf lint` holds the proto to buf's STANDARD
# style; `buf breaking` compares it with the released baseline image in baseline/ (see
# tests/contract/README.md for how a release updates it).
version: v2
modules:
  - path: .
    excludes:
      - baseline
lint:
  use:
    - STANDARD
breaking:
  use:
    - FILE
