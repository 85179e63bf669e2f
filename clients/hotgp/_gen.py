"""Generate ``hotgp/_proto/hotgp_pb2.py`` (and ``.pyi``) from ``proto/hotgp.proto``.

Run ``python -m hotgp._gen`` (or ``clients/scripts/gen_proto.py``) after changing the
schema and commit the result; ``tests/test_service_proto.py`` fails while the checked-in
module is out of date. Needs ``grpcio-tools`` (a development requirement only).
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

PACKAGE_DIR = Path(__file__).resolve().parent
REPO_ROOT = PACKAGE_DIR.parent.parent
PROTO_FILE = REPO_ROOT / "proto" / "hotgp.proto"
OUT_DIR = PACKAGE_DIR / "_proto"
GENERATED = ("hotgp_pb2.py", "hotgp_pb2.pyi")


def generate(out_dir: Path = OUT_DIR, proto_file: Path = PROTO_FILE) -> list[Path]:
    """Compile ``proto_file`` into ``out_dir``; return the generated files."""
    from grpc_tools import protoc  # development dependency: import only when generating

    out_dir.mkdir(parents=True, exist_ok=True)
    include = str(protoc._get_resource_file_name("grpc_tools", "_proto"))
    args = [
        "grpc_tools.protoc",
        f"-I{proto_file.parent}",
        f"-I{include}",
        f"--python_out={out_dir}",
        f"--pyi_out={out_dir}",
        str(proto_file),
    ]
    rc = protoc.main(args)
    if rc != 0:
        raise RuntimeError(f"protoc failed ({rc}) on {proto_file}")
    return [out_dir / name for name in GENERATED]


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", type=Path, default=OUT_DIR, help="output directory")
    parser.add_argument("--proto", type=Path, default=PROTO_FILE, help="the .proto file")
    args = parser.parse_args(argv)
    for path in generate(args.out, args.proto):
        print(path)
    return 0


if __name__ == "__main__":
    sys.exit(main())
