"""How much a submission of a study's carries weighs as git sends it: the binary diffs of every commit since a base,
added up, plus what the working tree would add.

A carry is ~25 MB of networks and optimizer states a run, rewritten at every save; git's binary diff of a rewritten
file holds both sides (the old content to remove, the new to add, each deflated and base85-coded), so one carry
commit of two runs is ~120 MB of diffs, and three such commits in one submission passed the 256 MiB that a
submission may hold (the study lost two sessions' runs that way). Counted per commit, as the limit is: a file added
in one commit and rewritten in the next counts twice.
"""

from __future__ import annotations

import subprocess
from dataclasses import dataclass
from pathlib import Path

#: What one submission may hold, the diffs of all its commits added up as text.
SUBMISSION_LIMIT_MIB = 256
_CHUNK = 1 << 20


@dataclass(frozen=True)
class DiffSize:
    """The diffs since ``base``: ``commits`` (rev, bytes) oldest first, and ``working`` bytes not committed yet."""

    base: str
    commits: tuple[tuple[str, int], ...]
    working: int

    @property
    def total(self) -> int:
        return sum(size for _, size in self.commits) + self.working

    def describe(self) -> str:
        return (f"diffs since {self.base}: {self.total / 2**20:.0f} MiB ({len(self.commits)} commits "
                f"{sum(size for _, size in self.commits) / 2**20:.0f} MiB, uncommitted {self.working / 2**20:.0f} MiB;"
                f" a submission holds at most {SUBMISSION_LIMIT_MIB} MiB)")


def _git(repo: Path, *args: str) -> str:
    done = subprocess.run(["git", "-C", str(repo), *args], capture_output=True, text=True)
    if done.returncode != 0:
        raise ValueError(f"git {' '.join(args)} failed in {repo}: {done.stderr.strip()}")
    return done.stdout


def _counted(repo: Path, *args: str) -> int:
    """The bytes ``git ARGS`` prints, counted as they stream (a carry's diff is over 100 MB)."""
    with subprocess.Popen(["git", "-C", str(repo), *args], stdout=subprocess.PIPE, stderr=subprocess.PIPE) as proc:
        size = 0
        while chunk := proc.stdout.read(_CHUNK):
            size += len(chunk)
        err = proc.stderr.read().decode()
    if proc.returncode not in (0, 1):  # --no-index exits 1 when the two sides differ
        raise ValueError(f"git {' '.join(args)} failed in {repo}: {err.strip()}")
    return size


def diff_size(repo: Path, base: str) -> DiffSize:
    """The binary diffs of ``repo``'s commits in ``base..HEAD`` (each against its first parent) and of its working
    tree against HEAD (tracked changes, and untracked files that git does not ignore, as ``git add`` would take)."""
    top = Path(_git(repo, "rev-parse", "--show-toplevel").strip())
    _git(top, "rev-parse", "--verify", f"{base}^{{commit}}")
    revs = _git(top, "rev-list", "--reverse", "--first-parent", f"{base}..HEAD").split()
    commits = tuple((rev[:7], _counted(top, "diff", "--binary", f"{rev}~1", rev)) for rev in revs)
    working = _counted(top, "diff", "--binary", "HEAD")
    for name in _git(top, "ls-files", "--others", "--exclude-standard", "-z").split("\0"):
        if name:
            working += _counted(top, "diff", "--binary", "--no-index", "--", "/dev/null", name)
    return DiffSize(base, commits, working)
