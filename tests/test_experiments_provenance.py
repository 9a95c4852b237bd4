"""``experiment`` records its commit and refuses a dirty tree unless ``--allow-dirty`` (issue 13, part 2)."""

from __future__ import annotations

import subprocess
from pathlib import Path

import pytest

from clients.experiments import provenance


def _git(cwd: Path, *args: str) -> str:
    return subprocess.run(["git", *args], cwd=cwd, capture_output=True, text=True, check=True).stdout


@pytest.fixture()
def repo(tmp_path: Path) -> Path:
    r = tmp_path / "repo"
    r.mkdir()
    _git(r, "init", "-q")
    _git(r, "config", "user.email", "t@example.org")
    _git(r, "config", "user.name", "t")
    (r / "a.py").write_text("x = 1\n")
    _git(r, "add", "a.py")
    _git(r, "commit", "-q", "-m", "a")
    return r


def test_a_clean_checkout_is_its_commit(repo: Path) -> None:
    st = provenance.git_state(repo)
    assert st["commit"] == _git(repo, "rev-parse", "HEAD").strip() and len(st["commit"]) == 40
    assert st["dirty"] is False and st["changed"] == [] and st["allow_dirty"] is False
    assert st["describe"] == st["commit"][:12]


def test_changed_and_untracked_files_make_it_dirty_but_the_output_folder_and_docs_do_not(repo: Path) -> None:
    (repo / "out").mkdir()
    (repo / "out" / "runs.partial.jsonl").write_text("{}\n")
    assert provenance.git_state(repo, exclude=repo / "out")["dirty"] is False
    assert provenance.git_state(repo)["changed"] == ["out/runs.partial.jsonl"]  # not excluded: it counts
    (repo / "docs" / "results").mkdir(parents=True)
    (repo / "docs" / "results" / "runs.csv").write_text("a\n")  # another sweep's published results: not code
    assert provenance.git_state(repo, exclude=repo / "out")["dirty"] is False
    (repo / "a.py").write_text("x = 2\n")
    (repo / "b.py").write_text("y = 1\n")
    st = provenance.git_state(repo, exclude=repo / "out", allow_dirty=True)
    assert st["dirty"] is True and sorted(st["changed"]) == ["a.py", "b.py"] and st["allow_dirty"] is True
    assert st["describe"].endswith("-dirty")
    text = provenance.dirty_error(st)
    assert "a.py" in text and "--allow-dirty" in text and st["commit"][:12] in text


def test_outside_a_checkout_there_is_no_commit_and_nothing_to_refuse(tmp_path: Path) -> None:
    st = provenance.git_state(tmp_path)
    assert st == {"commit": "", "describe": "", "dirty": False, "changed": [], "allow_dirty": False}


def _dirty_state(**_: object) -> dict[str, object]:
    return {"commit": "f" * 40, "describe": "f" * 12 + "-dirty", "dirty": True, "changed": ["estimators/x.py"],
            "allow_dirty": bool(_.get("allow_dirty"))}  # fmt: skip


def test_the_command_refuses_a_dirty_tree_and_writes_allow_dirty_into_the_results(tmp_path, monkeypatch, capsys):
    import json
    import sys

    sys.path.insert(0, str(Path(__file__).parent))
    from _experiment_data import write_short_map

    from clients.cli import main

    monkeypatch.setattr(provenance, "git_state", _dirty_state)
    short_map = write_short_map(tmp_path)
    out = tmp_path / "out"
    argv = ["experiment", "noise", "--runs", "1", "--loops", "1", "--map", short_map, "--noise", "0.1,1",
            "--particles", "5", "--estimators", "fastslam1", "--jobs", "1", "--out", str(out)]  # fmt: skip
    assert main(argv) == 2
    err = capsys.readouterr().err
    assert "uncommitted changes (estimators/x.py)" in err and "--allow-dirty" in err
    assert not out.exists()  # refused before anything was written
    capsys.readouterr()
    assert main([*argv, "--allow-dirty", "--json"]) == 0
    meta = json.loads((out / "meta.json").read_text())
    summary = json.loads(capsys.readouterr().out)  # --json: the summary on stdout, the meta record in it
    n_rows = len((out / "runs.csv").read_text().splitlines()) - 1
    assert summary["out"] == str(out) and summary["runs"] == n_rows == 1 and summary["meta"]["commit"] == meta["commit"]
    assert str(out / "runs.csv") in summary["files"] and all(Path(f).is_file() for f in summary["files"])
    assert meta["commit"]["dirty"] is True and meta["commit"]["allow_dirty"] is True
    assert meta["commit"]["changed"] == ["estimators/x.py"] and meta["command"].endswith("--allow-dirty")
    md = (out / "results.md").read_text()
    assert f"commit: {'f' * 40} with uncommitted changes, run with --allow-dirty: estimators/x.py" in md
    assert "backend: in-process" in md


def test_ray_flags_need_ray_and_name_the_extra(tmp_path, monkeypatch, capsys):
    """Without the ray package, ``--ray`` is one line naming the extra (nothing written); ``--ray-logs``
    alone is refused."""
    from clients.cli import main

    monkeypatch.setattr(provenance, "git_state", _dirty_state)
    monkeypatch.setitem(sys_modules(), "ray", None)  # `import ray` now raises ImportError
    out = tmp_path / "out"
    argv = ["experiment", "noise", "--runs", "1", "--loops", "1", "--noise", "0.1,1", "--estimators", "fastslam1",
            "--out", str(out), "--allow-dirty"]  # fmt: skip
    assert main([*argv, "--ray"]) == 2
    err = capsys.readouterr().err
    assert 'pip install -e ".[ray]"' in err and "Traceback" not in err
    assert not (out / "runs.partial.jsonl").exists()
    assert main([*argv, "--ray-logs", str(tmp_path / "logs")]) == 2
    assert "expected --ray as well" in capsys.readouterr().err


def sys_modules() -> dict[str, object]:
    import sys

    return sys.modules  # type: ignore[return-value]


def test_fingerprint_covers_every_scoring_module() -> None:
    """The sweep's source fingerprint hashes every module that computes its numbers: a split of
    service/scoring.py must not drop the new modules from it."""
    from clients.experiments.provenance import SOURCE_DIRS, source_fingerprint

    root = Path(__file__).resolve().parents[1]
    for f in sorted((root / "service").glob("scor*.py")):
        assert f"service/{f.name}" in SOURCE_DIRS, f"service/{f.name} is not in SOURCE_DIRS"
    assert source_fingerprint(root)["sha256"]


def test_a_tracked_docs_change_does_not_make_the_describe_dirty(repo: Path) -> None:
    """Regenerating published results (tracked files under docs/) between two sweeps leaves the second
    sweep's software line as clean as its commit line (git describe --dirty alone would say -dirty)."""
    (repo / "docs").mkdir()
    (repo / "docs" / "r.md").write_text("1\n")
    _git(repo, "add", "docs/r.md")
    _git(repo, "commit", "-q", "-m", "docs")
    (repo / "docs" / "r.md").write_text("2\n")
    st = provenance.git_state(repo)
    assert st["dirty"] is False and st["describe"] == st["commit"][:12]
    (repo / "a.py").write_text("x = 3\n")
    assert provenance.git_state(repo)["describe"] == st["commit"][:12] + "-dirty"
