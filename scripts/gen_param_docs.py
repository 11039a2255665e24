"""Write docs/parameters.md (and docs/population.md) from the world's parameter definitions.

    python scripts/gen_param_docs.py            # (re)write docs/parameters.md
    python scripts/gen_param_docs.py --check    # exit 1 if the committed file is out of date
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

try:
    import pourfeel  # noqa: F401
except ModuleNotFoundError:  # run from a checkout without `pip install -e .`
    sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from pourfeel.docs import render_parameters_md  # noqa: E402

DEFAULT = Path(__file__).resolve().parents[1] / "docs" / "parameters.md"


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", type=Path, default=DEFAULT, help="where to write (default: docs/parameters.md)")
    ap.add_argument("--check", action="store_true", help="only check that the file is up to date")
    args = ap.parse_args(argv)
    if args.out == DEFAULT:  # the robot population's table lives next to it
        from pourfeel.sim.population import render_population_md

        pop = DEFAULT.parent / "population.md"
        if args.check and (pop.read_text() if pop.exists() else "") != render_population_md():
            print(f"{pop} is out of date; run: python scripts/gen_param_docs.py", file=sys.stderr)
            return 1
        if not args.check:
            pop.write_text(render_population_md())
    text = render_parameters_md()
    if args.check:
        current = args.out.read_text() if args.out.exists() else ""
        if current != text:
            print(f"{args.out} is out of date; run: python scripts/gen_param_docs.py", file=sys.stderr)
            return 1
        print(f"{args.out} is up to date")
        return 0
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(text)
    print(f"wrote {args.out} ({text.count(chr(10))} lines)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
