"""Put a study's saved runs back into a runs dir on a new machine, so that the study command goes on from them.

The reverse of :mod:`benchmarks.study.save_runs`: for every saved run whose folder the runs dir lacks, a carried
one (``carry/``) is unpacked (``vmbrl3 unpack``: its replay's frames rendered again) and resumes from its
checkpoint; a finished one (``finished.json``) gets its curve files and that record, which the runner counts as
finished; any other starts over, which is said. The runs' logs and the ledger come back too (where the runs dir
has none), so the study's record goes on. Runs the runs dir holds already are left as they are.

    python -m benchmarks.study.restore_runs --from benchmarks/results/sample_efficiency_100k_runs \
        --runs-dir runs/study100k
"""

from __future__ import annotations

import argparse
import shutil
import sys
from pathlib import Path

from benchmarks.study.runner import FINISHED, LEDGER, LOGS
from benchmarks.study.save_runs import CARRY, RUN_FILES, RUN_LOG
from vmbrl3_sb3.app.portable import unpack

FAILED = "cannot be unpacked"


def restore_runs(saved: Path, runs_dir: Path, env: str | None = None,
                 allow_divergence: bool = False) -> dict[str, str]:
    """Restore every run of ``saved`` that ``runs_dir`` lacks; returns {run: what was done}. A carried run that
    cannot be unpacked is named (``cannot be unpacked: ...``) and the others go on.

    :param env: the env to render carried runs with where theirs is an import path (``vmbrl3 unpack --env``)
    :param allow_divergence: keep re-simulated episodes whose rewards do not repeat (``vmbrl3 unpack
        --allow-divergence``: another CPU or simulator version)
    """
    if not saved.is_dir():
        raise FileNotFoundError(f"--from {saved} is not a folder: pass the folder save_runs wrote (its --to)")
    runs_dir.mkdir(parents=True, exist_ok=True)
    if (saved / LEDGER).is_file() and not (runs_dir / LEDGER).is_file():
        shutil.copyfile(saved / LEDGER, runs_dir / LEDGER)
    done: dict[str, str] = {}
    for folder in sorted(p for p in saved.iterdir() if (p / "config.yml").is_file()):
        target = runs_dir / folder.name
        if target.exists():
            done[folder.name] = "kept (the runs dir has it)"
            continue
        if (folder / CARRY).is_dir():
            try:
                record = unpack(folder / CARRY, target, env, allow_divergence)
            except ValueError as err:
                done[folder.name] = f"{FAILED}: {err}"
                continue
            diverged = f", {record['episodes_diverged']} episodes re-simulated" if record["episodes_diverged"] else ""
            done[folder.name] = (f"resumes from step {record['num_timesteps']} ({record['frames_rendered']} frames "
                                 f"rendered again in {record['seconds']} s, {record['frames_identical_fraction']:.2%} "
                                 f"identical{diverged})")
        elif (folder / FINISHED).is_file():
            target.mkdir()
            for name in (*RUN_FILES, FINISHED):
                if (folder / name).is_file():
                    shutil.copyfile(folder / name, target / name)
            done[folder.name] = "finished (curves and finished.json)"
        else:
            done[folder.name] = "not carried: starts over from step 0"
            continue
        log = runs_dir / LOGS / f"{folder.name}.log"
        if (folder / RUN_LOG).is_file() and not log.is_file():
            log.parent.mkdir(exist_ok=True)
            shutil.copyfile(folder / RUN_LOG, log)
    return done


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--from", dest="saved", type=Path, required=True, help="the folder save_runs wrote (its --to)")
    parser.add_argument("--runs-dir", type=Path, required=True, help="the study's --runs-dir (made if missing)")
    parser.add_argument("--env", default=None,
                        help="the env of carried runs whose env is an import path (imported only when named here)")
    parser.add_argument("--allow-divergence", action="store_true",
                        help="keep re-simulated episodes whose rewards do not repeat here (vmbrl3 unpack's flag)")
    args = parser.parse_args(argv)
    try:
        done = restore_runs(args.saved, args.runs_dir, args.env, args.allow_divergence)
    except (FileNotFoundError, OSError, ValueError) as err:
        print(f"{parser.prog}: error: {err}", file=sys.stderr)
        return 2
    for name, what in done.items():
        print(f"{name}: {what}")
    print(f"{len(done)} saved runs looked at; the study command with --runs-dir {args.runs_dir} goes on from them")
    return 1 if any(what.startswith(FAILED) for what in done.values()) else 0


if __name__ == "__main__":
    sys.exit(main())
