"""The examples of README.md and docs/: found, and run page by page.

Every fenced block of a page has a language. ``python`` and shell blocks (``bash``,
``sh``, ``shell``, ``console``: its ``$ `` lines) are examples: the test suite runs them
(tests/e2e/test_docs.py), each page's blocks in the order of the page, in one working folder
(a temporary copy of the repository's case, study and script folders) and with one Python
namespace for the page's Python blocks, as a reader who types them one after the other
would. Output is shown in ``text`` blocks; ``toml``, ``json`` and the like are data.

A block that must not run (it installs, serves, or takes minutes) says why on the line
before it, where a reviewer sees it::

    <!-- not-run: installs the environment and runs the main job -->

The same marker before a snippet include (``--8<-- "file"``) keeps the included file's
examples from running. A TOML block may say what it is, and is then validated as such:
``<!-- toml: case -->`` (a case file) or ``<!-- toml: study -->`` (a study file).

``python doc_examples.py BLOCKS.json`` runs the blocks listed in the file (the test's
driver; one process per page, so a page's Python blocks share their imports and names).
"""

from __future__ import annotations

import json
import os
import re
import subprocess
import sys
import time
import traceback
from dataclasses import asdict, dataclass
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]
PYTHON = ("python", "py")
SHELL = ("bash", "sh", "shell", "console")
DATA = ("text", "toml", "json", "yaml", "csv", "ini", "html")
_FENCE = re.compile(r"^(?P<indent>[ \t]*)(?P<fence>`{3,}|~{3,})[ \t]*(?P<lang>[^\s`{]*)")
_MARK = re.compile(r"^\s*<!--\s*(?P<key>not-run|toml)\s*:\s*(?P<value>.*?)\s*-->\s*$")
_SNIPPET = re.compile(r'^\s*-{1,}8<-{1,}\s+"(?P<path>[^"]+)"')


@dataclass
class Block:
    """A fenced block of a page: ``page`` (relative to the repository), ``line`` (1-based,
    of the opening fence), ``lang``, ``code``, and the marker before it (``not_run``: the
    reason; ``toml``: what the TOML is)."""

    page: str
    line: int
    lang: str
    code: str
    not_run: str | None = None
    toml: str | None = None

    @property
    def where(self) -> str:
        return f"{self.page}:{self.line}"

    @property
    def runs(self) -> bool:
        return self.lang in PYTHON + SHELL and self.not_run is None

    def script(self) -> str:
        """What runs: the block, or the ``$ `` lines of a console block."""
        if self.lang != "console":
            return self.code
        cmds, cont = [], False
        for line in self.code.splitlines():
            if line.startswith("$ ") or cont:
                cmds.append(line[2:] if line.startswith("$ ") and not cont else line)
                cont = line.rstrip().endswith("\\")
        return "\n".join(cmds) + "\n"


@dataclass
class Include:
    """A snippet include (``--8<-- "file"``) and the not-run marker before it."""

    page: str
    line: int
    path: str
    not_run: str | None


class DocError(ValueError):
    """A page whose blocks or markers break the rules above."""


def pages() -> list[Path]:
    """README.md and every Markdown page under docs/."""
    return [ROOT / "README.md"] + sorted((ROOT / "docs").rglob("*.md"))


def parse(path: Path) -> tuple[list[Block], list[Include]]:
    """The fenced blocks and snippet includes of a page; :class:`DocError` for a block
    without a language, a marker that stands before no block, or an unclosed fence."""
    rel = path.relative_to(ROOT).as_posix()
    lines = path.read_text().splitlines()
    blocks: list[Block] = []
    includes: list[Include] = []
    mark: tuple[str, str, int] | None = None
    i = 0
    while i < len(lines):
        line = lines[i]
        m = _MARK.match(line)
        if m:
            if mark is not None:
                raise DocError(f"{rel}:{mark[2]}: marker <!-- {mark[0]}: ... --> stands before no block")
            if not m.group("value"):
                raise DocError(f"{rel}:{i + 1}: marker <!-- {m.group('key')}: --> needs a reason or a kind")
            mark = (m.group("key"), m.group("value"), i + 1)
            i += 1
            continue
        s = _SNIPPET.match(line)
        if s:
            if mark is not None and mark[0] != "not-run":
                raise DocError(f"{rel}:{mark[2]}: a <!-- toml: --> marker before a snippet include")
            includes.append(Include(rel, i + 1, s.group("path"), mark[1] if mark else None))
            mark = None
            i += 1
            continue
        f = _FENCE.match(line)
        if not f:
            if line.strip() and mark is not None:
                raise DocError(f"{rel}:{mark[2]}: marker <!-- {mark[0]}: ... --> stands before no block")
            i += 1
            continue
        indent, fence, lang = f.group("indent"), f.group("fence"), f.group("lang").lower()
        start = i
        body: list[str] = []
        i += 1
        while i < len(lines):
            closing = lines[i].strip()
            if closing.startswith(fence[0] * len(fence)) and not closing.strip(fence[0]):
                break
            body.append(lines[i][len(indent):] if lines[i].startswith(indent) else lines[i].lstrip())
            i += 1
        else:
            raise DocError(f"{rel}:{start + 1}: the fence opened here is not closed")
        i += 1
        if not lang:
            raise DocError(f"{rel}:{start + 1}: a fenced block without a language; give python, bash or text "
                           f"(output), toml, ...")
        if lang not in PYTHON + SHELL + DATA:
            raise DocError(f"{rel}:{start + 1}: unknown block language {lang!r}; known: "
                           f"{list(PYTHON + SHELL + DATA)}")
        block = Block(rel, start + 1, lang, "\n".join(body) + "\n")
        if mark is not None:
            if mark[0] == "not-run":
                if lang not in PYTHON + SHELL:
                    raise DocError(f"{rel}:{mark[2]}: a not-run marker before a {lang} block, which never runs")
                block.not_run = mark[1]
            else:
                if lang != "toml" or mark[1] not in ("case", "study"):
                    raise DocError(f"{rel}:{mark[2]}: <!-- toml: {mark[1]} --> needs a toml block and the kind "
                                   "'case' or 'study'")
                block.toml = mark[1]
            mark = None
        blocks.append(block)
    if mark is not None:
        raise DocError(f"{rel}:{mark[2]}: marker <!-- {mark[0]}: ... --> stands before no block")
    return blocks, includes


def run_blocks(blocks: list[Block]) -> int:
    """Run blocks in order in the current folder: Python blocks in one namespace, shell
    blocks by bash with ``-e -o pipefail``. Returns 0, or 1 at the first failing block."""
    namespace: dict = {"__name__": "__main__"}
    for b in blocks:
        print(f"\n===== {b.where} ({b.lang})", flush=True)
        t0 = time.perf_counter()
        if b.lang in PYTHON:
            try:
                exec(compile(b.code, b.where, "exec"), namespace)
            except BaseException:  # noqa: BLE001 - reported, then the page fails
                traceback.print_exc()
                print(f"===== FAILED: the Python block at {b.where}", flush=True)
                return 1
        else:
            sys.stdout.flush()
            rc = subprocess.run(["bash", "-e", "-o", "pipefail", "-c", b.script()]).returncode
            if rc != 0:
                print(f"===== FAILED: the shell block at {b.where} exited with {rc}", flush=True)
                return 1
        print(f"===== {b.where}: {time.perf_counter() - t0:.1f} s", flush=True)
    return 0


def main(blocks_json: str) -> int:
    blocks = [Block(**b) for b in json.loads(Path(blocks_json).read_text())]
    return run_blocks(blocks)


def dump(blocks: list[Block], path: Path) -> None:
    path.write_text(json.dumps([asdict(b) for b in blocks]))


if __name__ == "__main__":
    os.environ.setdefault("MPLBACKEND", "Agg")
    sys.exit(main(sys.argv[1]))
