"""benchmarks.study.diff_size and save_runs --since: a submission's diffs added up per commit, as its limit counts."""

import os
import subprocess

import pytest

from benchmarks.study.diff_size import diff_size
from benchmarks.study.save_runs import main as save_main

_GIT = {"GIT_AUTHOR_NAME": "t", "GIT_AUTHOR_EMAIL": "t@t", "GIT_COMMITTER_NAME": "t", "GIT_COMMITTER_EMAIL": "t@t"}


def _git(repo, *args):
    return subprocess.run(["git", "-C", str(repo), *args], check=True, capture_output=True, text=True,
                          env={**os.environ, **_GIT}).stdout.strip()


def _commit(repo, message):
    _git(repo, "add", "-A")
    _git(repo, "commit", "-q", "-m", message)
    return _git(repo, "rev-parse", "HEAD")


@pytest.fixture
def repo(tmp_path):
    _git(tmp_path, "init", "-q")
    (tmp_path / "README").write_text("a study\n")
    (tmp_path / "ignored").mkdir()
    (tmp_path / ".gitignore").write_text("ignored/\n")
    return tmp_path


def test_a_rewritten_binary_counts_in_every_commit_both_sides(repo):
    """Three commits that rewrite one incompressible 400 kB file weigh ~3x what one does: each diff holds the old
    content and the new (deflated, base85: 1.25x each), and the files not committed yet count too."""
    base = _commit(repo, "base")
    carry = repo / "carry.bin"
    carry.write_bytes(os.urandom(400_000))
    _commit(repo, "first carry")
    one = diff_size(repo, base)
    assert len(one.commits) == 1 and one.working == 0
    assert 1.2 * 400_000 < one.total < 1.35 * 400_000  # the new side alone
    for n in (2, 3):
        carry.write_bytes(os.urandom(400_000))
        _commit(repo, f"carry {n}")
    three = diff_size(repo, base)
    assert [rev for rev, _ in three.commits][0] == one.commits[0][0]
    assert 4.5 * one.total < three.total < 5.5 * one.total  # 1 + 2 + 2 sides

    (repo / "new.bin").write_bytes(os.urandom(200_000))  # untracked
    (repo / "ignored" / "replay.npz").write_bytes(os.urandom(500_000))  # ignored: never sent
    carry.write_bytes(os.urandom(100_000))  # tracked, rewritten, not committed
    now = diff_size(repo, base)
    assert now.commits == three.commits
    assert 1.2 * 700_000 < now.working < 1.35 * 700_000
    assert "4 commits" not in now.describe() and "3 commits" in now.describe()


def test_save_runs_since_fails_past_the_budget_and_names_the_fix(repo, capsys):
    base = _commit(repo, "base")
    runs, saved = repo / "ignored" / "runs", repo / "saved"
    runs.mkdir()
    (saved / "run").mkdir(parents=True)
    (saved / "run" / "model.zip").write_bytes(os.urandom(1_000_000))
    assert save_main(["--runs-dir", str(runs), "--to", str(saved), "--since", base]) == 0
    out = capsys.readouterr().out
    assert f"diffs since {base}: 1 MiB (0 commits 0 MiB, uncommitted 1 MiB" in out
    assert save_main(["--runs-dir", str(runs), "--to", str(saved), "--since", base, "--max-diff-mib", "0.5"]) == 3
    err = capsys.readouterr().err
    assert "pass --max-diff-mib 0.5" in err and f"git reset --soft {base}" in err
    assert save_main(["--runs-dir", str(runs), "--to", str(saved), "--since", "nonesuch"]) == 2
    assert "nonesuch" in capsys.readouterr().err
