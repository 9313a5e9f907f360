"""Run the benchmark sections and write their tables (markdown).

Each section is a module ``mvtrack.bench.<name>`` with ``run(report)``, where
``report(title, header, rows)`` records one table. Sections whose module does
not exist yet are skipped. Tables go to stdout and, atomically, to ``--out``.
"""

from __future__ import annotations

import argparse
import importlib
import logging
import platform
import sys
import time

from ..fileio import atomic_write_text

SECTIONS = ("render", "track", "memory", "terms")
log = logging.getLogger("mvtrack.bench")


def _fmt(v) -> str:
    if isinstance(v, float):
        return f"{v:.3f}" if abs(v) < 100 else f"{v:.1f}"
    return str(v)


def markdown_table(title: str, header: list, rows: list) -> str:
    lines = [f"## {title}", "", "| " + " | ".join(map(str, header)) + " |",
             "|" + "|".join("---" for _ in header) + "|"]
    lines += ["| " + " | ".join(_fmt(v) for v in row) + " |" for row in rows]
    return "\n".join(lines) + "\n"


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m mvtrack.bench", description=__doc__.splitlines()[0])
    ap.add_argument("--out", default="bench/results.md", help="markdown file to write")
    ap.add_argument("--only", nargs="*", choices=SECTIONS, help="run only these sections")
    args = ap.parse_args(argv)
    logging.basicConfig(level=logging.WARNING, format="%(name)s: %(message)s")
    chunks = [f"# mvtrack benchmarks\n\n{time.strftime('%Y-%m-%d %H:%M')}, "
              f"{platform.machine()}, Python {platform.python_version()}\n"]

    def report(title, header, rows):
        text = markdown_table(title, header, rows)
        sys.stdout.write("\n" + text)
        sys.stdout.flush()
        chunks.append(text)

    for name in args.only or SECTIONS:
        try:
            mod = importlib.import_module(f"{__package__}.{name}")
        except ModuleNotFoundError as exc:
            if exc.name == f"{__package__}.{name}":
                log.warning("bench section %s not present, skipped", name)
                continue
            raise
        mod.run(report)
    atomic_write_text(args.out, "\n".join(chunks))
    return 0


if __name__ == "__main__":
    sys.exit(main())
