"""The OpenAPI document the app serves, kept in ``openapi/openapi.json``.

``python -m service.openapi`` rewrites the file; ``python -m service.openapi --check``
exits 1 when the file differs from what the app serves (a test runs the same check).
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

PATH = Path(__file__).resolve().parents[1] / "openapi" / "openapi.json"


def document() -> dict:
    from .main import create_app

    return create_app().openapi()


def render(doc: dict) -> str:
    return json.dumps(doc, indent=2, ensure_ascii=False) + "\n"


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m service.openapi", description=__doc__)
    parser.add_argument("--check", action="store_true",
                        help="compare instead of writing; exit 1 when they differ")
    parser.add_argument("--out", type=Path, default=PATH)
    args = parser.parse_args(argv)
    text = render(document())
    if args.check:
        current = args.out.read_text() if args.out.exists() else ""
        if current != text:
            print(f"{args.out} is out of date: run python -m service.openapi", file=sys.stderr)
            return 1
        print(f"{args.out} is up to date")
        return 0
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(text)
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
