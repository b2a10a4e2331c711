"""Print every bad input of the test corpus with the exit code and the message it produces.

    .venv/bin/python scripts/bad_inputs_table.py [--markdown] [--study]

Runs ``exutorso run`` on each case file of ``tests/e2e/bad_inputs/`` (as the corpus test
does) and prints one row per file: the file, its exit code, whether the code and the key
words in its ``# expect:`` header held, and the one ``error:`` message the user sees.
``--study`` adds bad study files run through ``exutorso study`` (misspelt keys, unknown
parameters, empty ranges and grids). Nothing is written outside a temporary folder.
"""

from __future__ import annotations

import argparse
import contextlib
import io
import sys
import tempfile
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
CORPUS = ROOT / "tests" / "e2e" / "bad_inputs"

#: bad study files, run through ``exutorso study`` (what they show: the study file's text)
BASE = ROOT / "cases" / "bone_pads.toml"
STUDIES = {
    "misspelt top-level key": f'base = "{BASE}"\nn_worker = 2\n[plan]\nkind = "grid"\ngrid = {{ "params.mu" = [1.0] }}\n',
    "unknown plan kind": f'base = "{BASE}"\n[plan]\nkind = "sobol"\n',
    "empty grid": f'base = "{BASE}"\n[plan]\nkind = "grid"\n',
    "grid value the case refuses": f'base = "{BASE}"\n[plan]\nkind = "grid"\ngrid = {{ "params.mu" = [1.0, -2.0] }}\n',
    "misspelt parameter in a grid": f'base = "{BASE}"\n[plan]\nkind = "grid"\ngrid = {{ "params.kv_gama" = [1.0] }}\n',
    "empty range (low > high)": f'base = "{BASE}"\n[plan]\nkind = "sample"\nn = 8\nparams = {{ kv_gamma = [1.2, 0.8] }}\n',
    "ratio range through zero": f'base = "{BASE}"\n[plan]\nkind = "sample"\nn = 8\nparams = {{ mu = [-1.0, 1.0] }}\n',
    "no parameters": f'base = "{BASE}"\n[plan]\nkind = "sample"\nn = 8\n',
    "Sobol size not a power of 2": f'base = "{BASE}"\n[plan]\nkind = "sample"\nn = 10\nparams = {{ mu = [0.5, 1.5] }}\n',
    "missing base case": '[plan]\nkind = "grid"\ngrid = { "params.mu" = [1.0] }\n',
}


def _expect(path: Path) -> tuple[int, list[str]]:
    head = path.read_text().splitlines()[0]
    code, *words = [w.strip() for w in head[len("# expect:"):].split("|")]
    return int(code), words


def run_corpus() -> list[dict]:
    from exutorso.cli import main

    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        for path in sorted(CORPUS.glob("*.toml")):
            code, words = _expect(path)
            err = io.StringIO()
            with contextlib.redirect_stderr(err), contextlib.redirect_stdout(io.StringIO()):
                got = main(["run", str(path), "--out", str(Path(tmp) / path.stem)])
            msg = err.getvalue().strip()
            ok = got == code and all(w in msg for w in words) and "Traceback" not in msg
            rows.append({"input": path.name, "exit": got, "as expected": ok,
                         "message": msg.replace(str(ROOT) + "/", "")})
    return rows


def run_studies() -> list[dict]:
    from exutorso.cli import main

    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        for i, (what, text) in enumerate(STUDIES.items()):
            path = Path(tmp) / f"study{i}.toml"
            path.write_text(text)
            err = io.StringIO()
            with contextlib.redirect_stderr(err), contextlib.redirect_stdout(io.StringIO()):
                got = main(["study", str(path), "--out", str(Path(tmp) / f"out{i}")])
            msg = err.getvalue().strip().replace(str(path), "study.toml").replace(str(ROOT) + "/", "")
            ok = got == 2 and msg.startswith("error: ") and "Traceback" not in msg
            rows.append({"input": f"study: {what}", "exit": got, "as expected": ok, "message": msg})
    return rows


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--markdown", action="store_true", help="a Markdown table (default: plain text)")
    ap.add_argument("--study", action="store_true", help="also the bad study files")
    a = ap.parse_args(argv)
    rows = run_corpus() + (run_studies() if a.study else [])
    if a.markdown:
        print("| input | exit | as expected | message |\n|---|---|---|---|")
        for r in rows:
            m = r["message"].replace("|", "\\|").replace("\n", " ")
            print(f"| `{r['input']}` | {r['exit']} | {'yes' if r['as expected'] else 'NO'} | {m} |")
    else:
        for r in rows:
            print(f"{r['input']}  [exit {r['exit']}{'' if r['as expected'] else ', NOT AS EXPECTED'}]")
            print("    " + r["message"].replace("\n", "\n    "))
    bad = [r["input"] for r in rows if not r["as expected"]]
    if bad:
        print(f"\n{len(bad)} input(s) not as expected: {', '.join(bad)}", file=sys.stderr)
    return 1 if bad else 0


if __name__ == "__main__":
    sys.exit(main())
