"""The reference implementation's own training throughput, installed from its public repository.

Run: python benchmarks/reference_code.py --env heavenhell-3 [--agent asym-ac|asym-ac-ais]
         [--workdir runs/reference-code] [--sources DIR] [--warmup 10] [--window 60]

The reference code (Baisero & Amato's asym-rlpo, the actor-critic code behind Sinha & Mahajan
(2023), "Asymmetric actor-critic with approximate information state", and the fork of it with
the approximate information state, ``main_a2c_ais.py``) is not on PyPI and is never copied into
this repository. This script clones both and the three repositories they import at the commits
in :data:`REPOS` into ``WORKDIR/src`` (or copies them from ``--sources DIR``, one folder per
name of :data:`REPOS`, for machines without GitHub access), builds a virtual environment for
them in ``WORKDIR/venv`` (gym 0.21 needs old build tooling), and runs the agent's script
(:data:`SCRIPTS`) unchanged for ``asym-a2c`` on the env's reference id, with ``--seed 0`` and
the episode cap of ``gradvar train --reference``. Throughput is read from outside: a driver wraps
the sampling function before the script imports it and records the env steps and the time of
every batch; the rate is the env steps per second over ``--window`` seconds after
``--warmup`` seconds, at 1 thread. Where cloning or installing fails, the script says why in
one line and reports nothing (:func:`reference_rate` returns None).
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

from agents.config import resolve

#: name -> (public repository, commit); both asym-rlpo versions import the other three.
REPOS = {
    "asym-rlpo": ("https://github.com/abaisero/asym-rlpo", "5b6ded2"),
    "asym-rlpo-ais": ("https://github.com/amitfishy/asym-rlpo", "586f100"),
    "gym-pomdps": ("https://github.com/abaisero/gym-pomdps", "81ffa37"),
    "rl-parsers": ("https://github.com/abaisero/rl-parsers", "da1b488"),
    "gym-gridverse": ("https://github.com/abaisero/gym-gridverse", "07909d9"),
}
#: gradvar agent -> (the repository of :data:`REPOS`, its script, the module of the sampling
#: function that the script imports and the driver times).
SCRIPTS = {
    "asym-ac": ("asym-rlpo", "main_a2c.py", "asym_rlpo.sampling"),
    "asym-ac-ais": ("asym-rlpo-ais", "main_a2c_ais.py", "asym_rlpo.sampling_ais"),
}
#: gradvar env -> the reference's gym id.
REFERENCE_IDS = {
    "heavenhell-3": "POMDP-heavenhell_3-episodic-v0",
    "heavenhell-4": "POMDP-heavenhell_4-episodic-v0",
    "car-flag": "extra-car-flag-v0",
    "cleaner": "extra-cleaner-v0",
}
#: pip steps of the environment, in order: gym 0.21 builds only with these old tools and
#: without build isolation; the torch wheel pulls a setuptools without ``pkg_resources``, which
#: gym-pomdps imports, hence the last pin.
INSTALL_STEPS = (
    ["pip<24.1", "setuptools<66", "wheel<0.40"],
    ["numpy==1.26.4"],
    ["--no-build-isolation", "gym==0.21.0"],
    ["torch==2.13.0"],
    ["ply", "more-itertools", "pyyaml", "schema", "wandb", "matplotlib"],
    ["setuptools>=77.0.3,<81"],
)
#: Imported by asym-rlpo, made importable by a .pth file rather than installed.
HELPERS = ("rl-parsers", "gym-pomdps", "gym-gridverse")

#: Runs in the reference's environment: wraps its sampling function (before the script imports
#: it by name), runs the script as its own __main__, prints {"steps_per_second": ...} once the
#: window is over and exits.
DRIVER = """\
import importlib, json, os, runpy, sys, time
repo, script, module = sys.argv[1], sys.argv[2], sys.argv[3]
warmup, window = float(sys.argv[4]), float(sys.argv[5])
sys.path.insert(0, repo)
os.chdir(repo)
import asym_rlpo.algorithms  # first, as the scripts do: the package's imports are circular
sampling = importlib.import_module(module)
original = sampling.sample_episodes
marks = []
def timed(*args, **kwargs):
    episodes = original(*args, **kwargs)
    steps = (marks[-1][1] if marks else 0) + sum(len(e) for e in episodes)
    marks.append((time.perf_counter(), steps))
    if marks[-1][0] - marks[0][0] >= warmup + window:
        start = next(m for m in marks if m[0] - marks[0][0] >= warmup)
        rate = (marks[-1][1] - start[1]) / (marks[-1][0] - start[0])
        print(json.dumps({"steps_per_second": rate}), flush=True)
        os._exit(0)
    return episodes
sampling.sample_episodes = timed
sys.argv = [script, *sys.argv[6:]]
runpy.run_path(script, run_name="__main__")
"""


class Unavailable(RuntimeError):
    """The reference code could not be fetched, installed or run here."""


def _run(cmd: list[str], what: str, **kwargs) -> subprocess.CompletedProcess:
    done = subprocess.run(cmd, capture_output=True, text=True, **kwargs)
    if done.returncode != 0:
        tail = (done.stderr or done.stdout).strip().splitlines()[-1:] or ["(no output)"]
        raise Unavailable(f"{what} failed: {tail[0]}")
    return done


def fetch_sources(src: Path, sources: Path | None) -> None:
    """Each repository of :data:`REPOS` at its commit under ``src/<name>``."""
    src.mkdir(parents=True, exist_ok=True)
    for name, (url, commit) in REPOS.items():
        dest = src / name
        if dest.exists():
            continue
        if sources is not None:
            if not (sources / name).is_dir():
                raise Unavailable(f"--sources {sources} has no folder {name}")
            shutil.copytree(sources / name, dest)
            continue
        _run(["git", "clone", "--quiet", url, str(dest)], f"git clone {url}")
        _run(["git", "-C", str(dest), "checkout", "--quiet", commit], f"checkout {commit}")


def install(workdir: Path, sources: Path | None = None) -> Path:
    """The Python of a ready environment for the reference code in ``workdir`` (built once;
    a repository of :data:`REPOS` that a workdir built before it was listed lacks is fetched)."""
    venv, ready = workdir / "venv", workdir / "READY"
    python = venv / "bin" / "python"
    fetch_sources(workdir / "src", sources)
    if ready.exists():
        return python
    _run([sys.executable, "-m", "venv", "--clear", str(venv)], "creating the venv")
    for step in INSTALL_STEPS:
        _run([str(python), "-m", "pip", "install", "--quiet", *step], f"pip install {step}")
    site = _run(
        [str(python), "-c", "import sysconfig; print(sysconfig.get_paths()['purelib'])"],
        "locating site-packages",
    ).stdout.strip()
    paths = "\n".join(str((workdir / "src" / name).resolve()) for name in HELPERS)
    Path(site, "reference-code.pth").write_text(paths + "\n")
    _run([str(python), "-c", "import gym_pomdps, gym_gridverse, rl_parsers"], "importing")
    ready.write_text(json.dumps(REPOS, indent=2))
    return python


def reference_rate(
    env: str,
    workdir: Path,
    sources: Path | None = None,
    warmup: float = 10.0,
    window: float = 60.0,
    agent: str = "asym-ac",
) -> float | None:
    """Env steps/s of the reference's asym-a2c (the script of ``agent``, :data:`SCRIPTS`) on
    ``env``, at 1 thread (None, with a message, where the code cannot be installed or run
    here)."""
    if env not in REFERENCE_IDS:
        print(f"reference code: no reference id for {env}; known: {', '.join(REFERENCE_IDS)}")
        return None
    if agent not in SCRIPTS:
        print(f"reference code: no reference script for {agent}; known: {', '.join(SCRIPTS)}")
        return None
    name, script, module = SCRIPTS[agent]
    try:
        python = install(workdir, sources)
        driver = workdir / "driver.py"
        driver.write_text(DRIVER)
        cap = resolve(env, "asym-ac", reference=True).max_episode_steps
        args = [REFERENCE_IDS[env], "asym-a2c", "--seed", "0"]
        args += ["--max-simulation-timesteps", "1000000000", "--max-episode-timesteps", str(cap)]
        repo = str((workdir / "src" / name).resolve())
        one_thread = {"OMP_NUM_THREADS": "1", "MKL_NUM_THREADS": "1", "WANDB_MODE": "disabled"}
        done = _run(
            [str(python), str(driver), repo, script, module, str(warmup), str(window), *args],
            f"running {script} on {env}",
            env={**os.environ, **one_thread},
            timeout=warmup + window + 600,
        )
        return float(json.loads(done.stdout.strip().splitlines()[-1])["steps_per_second"])
    except (Unavailable, subprocess.TimeoutExpired, OSError, ValueError) as err:
        print(f"reference code unavailable, skipped: {err}")
        return None


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--env", default="heavenhell-3", choices=sorted(REFERENCE_IDS))
    p.add_argument("--agent", default="asym-ac", choices=sorted(SCRIPTS))
    p.add_argument("--workdir", type=Path, default=Path("runs/reference-code"))
    p.add_argument("--sources", type=Path, help="local checkouts, one folder per repository")
    p.add_argument("--warmup", type=float, default=10.0)
    p.add_argument("--window", type=float, default=60.0)
    args = p.parse_args()
    rate = reference_rate(
        args.env, args.workdir, args.sources, args.warmup, args.window, args.agent
    )
    if rate is not None:
        script = SCRIPTS[args.agent][1]
        print(f"reference code, {script} asym-a2c on {args.env}: {rate:.0f} env steps/s (1 thread)")


if __name__ == "__main__":
    main()
