"""Print a saved Meta-World protocol result (``paired.json`` / ``mt1_official.json``) as its
markdown tables, the per-training-seed table included, and with ``--write`` rewrite the
``.md`` beside it.

    python scripts/paired_report.py results/metaworld-pick-place-wall/paired.json
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from guardrl.experiments.paired import render_paired_markdown
from guardrl.io import atomic_write_bytes


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("result", type=Path, help="a paired.json or mt1_official.json")
    parser.add_argument("--write", action="store_true",
                        help="also rewrite the .md file beside the JSON")
    args = parser.parse_args()
    if not args.result.is_file():
        raise SystemExit(f"paired_report: no such file {args.result}")
    result = json.loads(args.result.read_text())
    text = render_paired_markdown(result)
    print(text)  # noqa: T201
    if args.write:
        atomic_write_bytes(args.result.with_suffix(".md"), text.encode())


if __name__ == "__main__":
    main()
