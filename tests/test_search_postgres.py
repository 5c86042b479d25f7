"""A search on a real PostgreSQL server (Optuna's RDB storage): a throwaway cluster made with
``initdb``/``pg_ctl`` as an unprivileged user, two sweep processes on one study, then the
cluster removed. Skipped where PostgreSQL's binaries are not installed (``.ci/run`` installs
Debian's ``postgresql``, so CI runs it)."""

import os
import shutil
import socket
import subprocess
import tempfile
from pathlib import Path

import optuna
import pytest

from jaxclip.train.rundir import read_metrics
from tests.test_search_processes import (
    BATCH_LINE,
    SHARED,
    assert_each_trial_is_its_single_run,
    finish,
    start,
)
from tests.test_sweep import write_spec


def postgres_bin() -> Path | None:
    found = shutil.which("initdb")
    if found:
        return Path(found).parent
    versions = sorted(Path("/usr/lib/postgresql").glob("*/bin/initdb"))
    return versions[-1].parent if versions else None


def free_port() -> int:
    with socket.socket() as probe:
        probe.bind(("127.0.0.1", 0))
        return probe.getsockname()[1]


@pytest.fixture(scope="module")
def postgres_url():
    binaries = postgres_bin()
    if binaries is None:
        pytest.skip("PostgreSQL is not installed (Debian: apt-get install postgresql)")
    root = Path(tempfile.mkdtemp(prefix="steve-audio-pg-"))
    as_user = []
    if os.geteuid() == 0:  # PostgreSQL refuses to run as root: the cluster is nobody's.
        as_user = ["runuser", "-u", "nobody", "--"]
        root.chmod(0o755)
    data, sockets = root / "data", root / "sockets"
    for folder in (data, sockets):
        folder.mkdir()
        if as_user:
            shutil.chown(folder, "nobody")
    port = free_port()

    def run(*command):
        subprocess.run([*as_user, *command], check=True, capture_output=True, timeout=120)

    run(str(binaries / "initdb"), "-D", str(data), "-A", "trust", "-U", "sweeper", "--no-sync")
    options = f"-p {port} -k {sockets} -c listen_addresses=127.0.0.1 -c fsync=off"
    run(str(binaries / "pg_ctl"), "-D", str(data), "-o", options, "-w", "-l",
        str(sockets / "server.log"), "start")  # fmt: skip
    try:
        yield f"postgresql+psycopg2://sweeper@127.0.0.1:{port}/postgres"
    finally:
        run(str(binaries / "pg_ctl"), "-D", str(data), "-m", "immediate", "stop")
        shutil.rmtree(root)


def test_two_processes_share_a_study_on_postgresql(data_dir, postgres_url):
    text = SHARED.replace("trials = 6", "trials = 4")
    spec = write_spec(data_dir, text, name="postgres.toml")
    out = data_dir / "postgres"
    processes = [start(spec, out, "--storage", postgres_url) for _ in range(2)]
    results = [finish(process) for process in processes]
    assert [code for code, _ in results] == [0, 0], [err[-2000:] for _, err in results]
    every = sorted(name for _, err in results for name in BATCH_LINE.findall(err))
    assert every == ["t000", "t001", "t002", "t003"]  # The budget, none twice.
    study = optuna.load_study(study_name=out.name, storage=postgres_url)
    counted = [t for t in study.get_trials() if not t.user_attrs.get("beyond_budget")]
    assert {t.state for t in counted} == {optuna.trial.TrialState.COMPLETE} and len(counted) == 4
    for trial in counted:
        records = read_metrics(out / "trials" / f"t{trial.number:03d}")
        assert trial.intermediate_values == {r["epoch"]: r["val_loss"] for r in records}
    assert_each_trial_is_its_single_run(data_dir, out, study)
