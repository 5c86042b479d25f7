"""Runs mutmut on one module at a time and reports each module's mutants: caught, equivalent
(reviewed in tests/mutmut_equivalent.txt) or surviving.

Not part of ``make test``: ``make mutate`` runs it after the hand list, and
``python tests/mutmut_modules.py jaxclip/memory.py`` runs one module. Each module runs in a
scratch copy of the tree under ``mutants-runs/`` (git ignores it), whose pyproject.toml tells
mutmut that module and the test files ``[tool.steve-audio.mutation-modules]`` lists for it, so
the working tree is never touched. A rerun continues where the last one stopped and re-tests
the functions that changed since.
"""

import argparse
import concurrent.futures
import os
import re
import shutil
import subprocess
import sys
import time
import tomllib
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
WORK = ROOT / "mutants-runs"
EQUIVALENT = ROOT / "tests" / "mutmut_equivalent.txt"
# Mutants only a test in another process catches (several devices or processes): mutmut, which
# runs a mutant against the tests that executed it in-process, never picks those tests. Each
# line names the test, which is run on the mutant to check the claim.
ELSEWHERE = ROOT / "tests" / "mutmut_caught_elsewhere.txt"
# A mutant whose tests fail, hang or crash. "suspicious" is mutmut's word for a test run that
# ended with an exit code it does not know: a test module that cannot even be imported under
# the mutant (a settings table that the mutant breaks is built at import).
CAUGHT = {"killed", "timeout", "segfault", "suspicious"}
RESULT_LINE = re.compile(r"^\s*(\S+): (.+)$")


def module_tests() -> dict[str, list[str]]:
    config = tomllib.loads((ROOT / "pyproject.toml").read_text())
    return config["tool"]["steve-audio"]["mutation-modules"]


def equivalent_mutants(path: Path = EQUIVALENT) -> dict[str, str]:
    """{mutant name: what follows it} from a reviewed file, ``NAME  # WHY`` a line
    (``EQUIVALENT``: why it is equivalent; ``ELSEWHERE``: ``NAME  TEST  # WHY``)."""
    if not path.is_file():
        return {}
    listed = {}
    for line in path.read_text().splitlines():
        if line.strip() and not line.startswith("#"):
            name, _, why = line.partition("#")
            listed[name.strip()] = why.strip()
    return listed


def scratch_copy(module: str, tests: list[str]) -> Path:
    """The tree's files (tracked and untracked, not ignored) in ``mutants-runs/MODULE``, with
    a [tool.mutmut] table for this module alone; mutmut's own state there is kept."""
    folder = WORK / module.removesuffix(".py").replace("/", ".")
    listed = subprocess.run(
        ["git", "ls-files", "-co", "--exclude-standard", "-z"],
        cwd=ROOT,
        capture_output=True,
        check=True,
    ).stdout.decode()
    for name in filter(None, listed.split("\0")):
        source, target = ROOT / name, folder / name
        if source.is_file():
            target.parent.mkdir(parents=True, exist_ok=True)
            shutil.copy2(source, target)
    pyproject = (ROOT / "pyproject.toml").read_text()
    table = (
        "[tool.mutmut]\n"
        f"source_paths = [{module!r}]\n"
        f"pytest_add_cli_args_test_selection = {tests!r}\n"
    )
    pyproject = re.sub(r"(?ms)^\[tool\.mutmut\]\n.*?^source_paths = \[.*?\]\n", table, pyproject)
    (folder / "pyproject.toml").write_text(pyproject)
    return folder


def results(folder: Path) -> dict[str, str]:
    """{mutant: status} of every mutant mutmut made in ``folder``."""
    listing = subprocess.run(
        [sys.executable, "-m", "mutmut", "results", "--all", "true"],
        cwd=folder,
        capture_output=True,
        text=True,
    ).stdout
    return {
        m.group(1): m.group(2).strip() for m in map(RESULT_LINE.match, listing.splitlines()) if m
    }


def catching_tests(path: Path = ELSEWHERE) -> dict[str, str]:
    """{mutant name: the pytest node id that catches it} from ``ELSEWHERE``."""
    listed = {}
    for line in path.read_text().splitlines() if path.is_file() else []:
        if line.strip() and not line.startswith("#"):
            name, test = line.partition("#")[0].split()
            listed[name] = test
    return listed


def caught_apart(folder: Path, name: str, test: str) -> bool:
    """Whether ``test`` fails with mutant ``name`` switched on. mutmut's trampolines read the
    mutant from the environment, which the test's own subprocesses inherit, so they run it
    too."""
    env = {**os.environ, "TF_CPP_MIN_LOG_LEVEL": "2", "MUTANT_UNDER_TEST": name}
    run = subprocess.run(
        [sys.executable, "-m", "pytest", "-p", "no:cacheprovider", "-q", "-x", test],
        cwd=folder / "mutants",
        env=env,
        capture_output=True,
    )
    return run.returncode not in (0, 5)  # 5: no such test, which catches nothing.


def run_module(module: str, tests: list[str], children: int) -> tuple[int, list[str]]:
    folder = scratch_copy(module, tests)
    started = time.perf_counter()
    env = {**os.environ, "TF_CPP_MIN_LOG_LEVEL": "2"}
    subprocess.run(
        [sys.executable, "-m", "mutmut", "run", "--max-children", str(children)],
        cwd=folder,
        env=env,
        stdout=subprocess.DEVNULL,
    )
    seconds = time.perf_counter() - started
    statuses = results(folder)
    equivalent, elsewhere = equivalent_mutants(), catching_tests()
    caught = [name for name, status in statuses.items() if status in CAUGHT]
    listed = [name for name in statuses if name in equivalent and name not in caught]
    claimed = [name for name in statuses if name in elsewhere and name not in caught]
    with concurrent.futures.ThreadPoolExecutor(children) as pool:  # Each test a subprocess.
        verdicts = pool.map(lambda name: caught_apart(folder, name, elsewhere[name]), claimed)
        apart = [name for name, verdict in zip(claimed, verdicts, strict=True) if verdict]
    surviving = sorted(set(statuses) - set(caught) - set(listed) - set(apart))
    print(
        f"{module}: {len(statuses)} mutants, {len(caught)} caught, {len(listed)} equivalent, "
        f"{len(apart)} caught in other processes, {len(surviving)} surviving "
        f"({seconds / 60:.1f} min)",
        flush=True,
    )
    for name in surviving:
        note = f"; {elsewhere[name]} passes with it" if name in elsewhere else ""
        print(f"  {statuses[name]:<12} {name}   (mutmut show {name}, in {folder}{note})")
    return len(surviving), surviving


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument(
        "modules", nargs="*", help="paths as pyproject.toml lists them (default: all)"
    )
    parser.add_argument("--max-children", type=int, default=os.cpu_count() or 1)
    args = parser.parse_args()
    table = module_tests()
    chosen = args.modules or list(table)
    unknown = [m for m in chosen if m not in table]
    if unknown:
        parser.error(f"not in [tool.steve-audio.mutation-modules]: {', '.join(unknown)}")
    surviving = sum(run_module(m, table[m], args.max_children)[0] for m in chosen)
    print(f"{len(chosen)} modules, {surviving} surviving mutants")
    return 1 if surviving else 0


if __name__ == "__main__":
    sys.exit(main())
