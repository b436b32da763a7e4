"""The local process pool and a local Ray instance give the same rows (seeded episodes)."""

import dataclasses
import shutil
import subprocess

import pytest
import ray  # noqa: F401 - the ray extra is installed by make test

from pss_drake.diagrams.batch import configurations, read_rows, run_batch
from pss_drake.scenarios.registry import case_by_id

TIMING = {"wall_time", "realtime_factor", "versions", "traceback"}


def _short_configs():
    case = dataclasses.replace(case_by_id("stack_00"), horizon=1.0)
    return configurations([case], ["plain_cbf", "backup_cbf"], poses=1)


def _rows(directory):
    return {
        (r["case_id"], r["method"]): {k: v for k, v in r.items() if k not in TIMING}
        for r in read_rows(directory)
    }


def test_process_pool_and_ray_reproduce_the_same_rows(tmp_path):
    configs = _short_configs()
    local = run_batch(configs, tmp_path / "local", workers=2, progress=False)
    ray_counts = run_batch(configs, tmp_path / "ray", workers=2, executor="ray", progress=False)
    assert local["errors"] == 0 and ray_counts["errors"] == 0
    assert local["ran"] == ray_counts["ran"] == 2
    assert _rows(tmp_path / "local") == _rows(tmp_path / "ray")
    rerun = run_batch(configs, tmp_path / "local", workers=2, progress=False)
    assert rerun["ran"] == 0 and rerun["skipped"] == 2


def test_unknown_executor_is_refused(tmp_path):
    with pytest.raises(ValueError, match="unknown executor"):
        run_batch(_short_configs(), tmp_path, executor="slurm", progress=False)


def test_only_short_single_worker_runs_stay_in_this_process():
    # Every episode leaves memory behind, so a long run with one worker goes to a
    # subprocess that is replaced, as runs with several workers do.
    from pss_drake.diagrams.batch import EPISODES_PER_WORKER, runs_in_process

    assert runs_in_process(1, 3)
    assert runs_in_process(0, EPISODES_PER_WORKER)
    assert not runs_in_process(1, EPISODES_PER_WORKER + 1)
    assert not runs_in_process(2, 1)
    assert runs_in_process(1, 20, limit=20) and not runs_in_process(1, 21, limit=20)


def test_a_local_ray_cluster_listens_on_the_loopback_interface_only():
    from pss_drake.diagrams.batch import _ray_on_loopback

    _ray_on_loopback()
    ray.init(num_cpus=1, include_dashboard=False, log_to_driver=False)
    try:
        assert ray.util.get_node_ip_address() == "127.0.0.1"
        if shutil.which("ss"):  # the sockets themselves, where iproute2 can list them
            listening = subprocess.run(["ss", "-ltnpH"], capture_output=True, text=True).stdout
            ray_lines = [line for line in listening.splitlines() if "gcs_server" in line]
            assert ray_lines, "the GCS server listens"
            for line in ray_lines:
                address = line.split()[3]
                assert address.startswith(("127.0.0.1:", "[::ffff:127.0.0.1]:")), line
    finally:
        ray.shutdown()
