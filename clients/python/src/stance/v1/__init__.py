"""Generated stubs of stance.v1 (proto/stance/v1/stance.proto)."""
