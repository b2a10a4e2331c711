"""The bad-input corpus: one small case file per failure (``tests/e2e/bad_inputs/``), each
headed ``# expect: <exit code> | <key word> | ...``. Every file must make ``exutorso run``
exit with that code and one message (no traceback) holding every key word."""

from pathlib import Path

import pytest

from exutorso.cli import main

CORPUS = Path(__file__).resolve().parent / "bad_inputs"
FILES = sorted(CORPUS.glob("*.toml"))


def _expect(path: Path) -> tuple[int, list[str]]:
    head = path.read_text().splitlines()[0]
    assert head.startswith("# expect:"), f"{path.name}: first line must be '# expect: code | words'"
    code, *words = [w.strip() for w in head[len("# expect:"):].split("|")]
    return int(code), words


def test_corpus_is_there():
    assert len(FILES) >= 25


@pytest.mark.parametrize("path", FILES, ids=[p.stem for p in FILES])
def test_bad_input(path, tmp_path, capsys):
    code, words = _expect(path)
    out = tmp_path / "run"
    assert main(["run", str(path), "--out", str(out)]) == code
    err = capsys.readouterr().err
    assert "Traceback" not in err
    assert err.startswith("error: ") and err.count("error: ") == 1, err
    for w in words:
        assert w in err, f"{path.name}: {w!r} not in: {err}"
    assert not out.exists(), "a refused run must leave no output folder"


def test_landmarks_missing_level(tmp_path, capsys):
    """A landmark file without one vertebra's table names the missing level."""
    src = Path(__file__).resolve().parents[2] / "cases" / "user_meshes_example"
    text = (src / "landmarks.toml").read_text()
    start = text.index("[bones.T7]")
    end = text.index("[bones.", start + 1)
    (tmp_path / "landmarks.toml").write_text(
        (text[:start] + text[end:]).replace('mesh = "', f'mesh = "{src}/'))
    case = tmp_path / "case.toml"
    case.write_text('[subject]\nsource = "meshes"\noptions = { landmarks = "landmarks.toml" }\n')
    assert main(["run", str(case), "--out", str(tmp_path / "run")]) == 2
    err = capsys.readouterr().err
    assert "missing bone table" in err and "T7" in err and "landmarks.toml" in err


def test_verbose_shows_the_traceback(tmp_path, capsys):
    assert main(["run", str(CORPUS / "misspelt_key.toml"), "--out", str(tmp_path / "r"), "--verbose"]) == 2
    err = capsys.readouterr().err
    assert "Traceback" in err and "did you mean 'tissue'" in err
