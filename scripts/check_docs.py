"""The docs describe the project as it is: no work-log headings, no issue numbers of this project's
tracker, no absolute paths of the machine something was measured on.

    python scripts/check_docs.py            # README.md, BENCHMARKS.md, docs/, src/ (make lint)
    python scripts/check_docs.py FILE...    # just these

Prints ``file:line: what: text`` for every offending line and exits 1 when there is one. An
external project's issue is cited by its URL (``https://github.com/OWNER/NAME/issues/N``), which
the check accepts.
"""

from __future__ import annotations

import re
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
DEFAULT = ["README.md", "BENCHMARKS.md", "docs", "src"]
SUFFIXES = {".md", ".py", ".yaml", ".yml", ".toml", ".txt"}
SKIP_PARTS = {"vendor", "node_modules", "__pycache__"}

URL = re.compile(r"https?://\S+")
RULES: list[tuple[str, re.Pattern[str]]] = [
    # "session 12", "Session 7:", "(sessions 5-6)", "since session 8": the work log's headings
    ("work-log heading", re.compile(r"\bsessions?\s+\d+", re.IGNORECASE)),
    # "issue 34", "issues 30 and 31", "issue #97", "(#12)": this project's tracker
    ("issue number", re.compile(r"\bissues?\s+#?\d+|(?:^|[\s(\[])#\d{1,5}\b", re.IGNORECASE)),
    # "research note E.6", "note E.6": the notes of a work area, not a citable source
    ("work-area note", re.compile(r"\b(?:research\s+)?note\s+[A-Z]\.\d+")),
    # a machine's own folders; example commands use relative paths
    ("absolute machine path", re.compile(r"(?<![\w.~])/(?:work|home|root|Users|mnt|scratch|tmp)/\S*")),
]


def offending(line: str) -> list[str]:
    """The rules ``line`` breaks (URLs left out)."""
    text = URL.sub("", line)
    return [name for name, pattern in RULES if pattern.search(text)]


def files(paths: list[str]) -> list[Path]:
    out = []
    for p in paths:
        path = (ROOT / p) if not Path(p).is_absolute() else Path(p)
        if path.is_dir():
            out += sorted(f for f in path.rglob("*") if f.is_file() and f.suffix in SUFFIXES
                          and not SKIP_PARTS & set(f.parts))
        elif path.is_file():
            out.append(path)
    return out


def check(paths: list[str]) -> list[str]:
    found = []
    for f in files(paths):
        for i, line in enumerate(f.read_text(encoding="utf-8", errors="replace").splitlines(), 1):
            for name in offending(line):
                rel = f.relative_to(ROOT) if f.is_relative_to(ROOT) else f
                found.append(f"{rel}:{i}: {name}: {line.strip()[:120]}")
    return found


def main(argv: list[str]) -> int:
    found = check(argv or DEFAULT)
    for f in found:
        print(f)
    if found:
        print(f"{len(found)} line(s) describe history or a machine, not the project (scripts/check_docs.py)",
              file=sys.stderr)
    return 1 if found else 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
