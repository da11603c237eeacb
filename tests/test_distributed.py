"""Monte Carlo and reproduce across two local CPU processes (jax.distributed, gloo collectives):
the same statistics and per-seed errors, bit for bit, as one process."""

import json
import os
import socket
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from jaxobs import JaxobsError
from jaxobs.cli import main
from jaxobs.parallel import initialize

ROOT = Path(__file__).resolve().parents[1]
ARGS = ["montecarlo", "--estimator", "ekf", "--seeds", "5", "--t-final", "0.3", "--chunk", "2"]


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def run_two(args, out_of) -> None:
    """``jaxobs *args`` as processes 0 and 1 of a local jax.distributed job; ``out_of(i)``: the
    arguments naming process i's outputs."""
    port = free_port()
    env = {**os.environ, "PYTHONPATH": f"{ROOT}{os.pathsep}{os.environ.get('PYTHONPATH', '')}",
           "JAX_PLATFORMS": "cpu"}
    procs = [subprocess.Popen(
        [sys.executable, "-m", "jaxobs", *args, "--coordinator", f"127.0.0.1:{port}",
         "--num-processes", "2", "--process-id", str(i), *out_of(i)],
        env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True) for i in range(2)]
    try:
        outs = [p.communicate(timeout=240) for p in procs]
    finally:
        for p in procs:
            p.kill()
    assert [p.returncode for p in procs] == [0, 0], outs


def test_two_processes_give_the_statistics_of_one(tmp_path):
    run_two(ARGS, lambda i: ["--out", str(tmp_path / f"p{i}.json"),
                             "--save-per-seed", str(tmp_path / f"p{i}.npz")])
    assert main([*ARGS, "--out", str(tmp_path / "one.json"),
                 "--save-per-seed", str(tmp_path / "one.npz")]) == 0
    two, one = (json.loads((tmp_path / f).read_text()) for f in ("p0.json", "one.json"))
    assert not (tmp_path / "p1.json").exists()  # process 0 writes
    assert two["processes"] == 2 and one["processes"] == 1
    assert two["windows"] == one["windows"] and two["diverged_seeds"] == one["diverged_seeds"]
    a, b = np.load(tmp_path / "p0.npz"), np.load(tmp_path / "one.npz")
    assert a["errors"].shape == (5, 1, 4)
    np.testing.assert_array_equal(a["errors"], b["errors"])
    np.testing.assert_array_equal(a["seeds"], b["seeds"])


STUDY = """
estimators = ["ekf"]
figures = false
[seeds]
count = 5
single_run = 3
[design]
methods = []
sweep = []
[scenario]
t_final = 0.3
windows = [[0.0, 0.3], [0.1, 0.3]]
"""


def test_reproduce_on_two_processes_gives_the_table_of_one(tmp_path):
    # 5 seeds in chunks of 2: process 0 runs seeds 0-1 and 4, process 1 seeds 2-3
    cfg = tmp_path / "s.toml"
    cfg.write_text(STUDY)
    args = ["reproduce", "--config", str(cfg), "--chunk", "2"]
    run_two(args, lambda i: ["--out", str(tmp_path / f"p{i}")])
    assert main([*args, "--out", str(tmp_path / "one")]) == 0
    assert not (tmp_path / "p1").exists()  # process 0 writes
    two, one = (json.loads((tmp_path / d / "results.json").read_text()) for d in ("p0", "one"))
    assert two["processes"] == 2 and one["processes"] == 1
    (r2,), (r1,) = two["table2"], one["table2"]
    for key in ("windows", "per_seed", "diverged_seeds", "single_run"):
        assert r2[key] == r1[key], key
    assert (tmp_path / "p0" / "table2.csv").read_text() == (tmp_path / "one" /
                                                            "table2.csv").read_text()


def test_initialize_flags():
    assert initialize() is False  # no flags, no cluster: one process
    assert initialize("127.0.0.1:1234", 1, 0) is False
    with pytest.raises(JaxobsError, match="give all three"):
        initialize("127.0.0.1:1234", 2, None)
    with pytest.raises(JaxobsError, match="--process-id: expected 0..1"):
        initialize("127.0.0.1:1234", 2, 2)
    with pytest.raises(JaxobsError, match="--coordinator: expected HOST:PORT"):
        initialize("localhost", 2, 0)


def test_cpu_devices_split_the_seeds_with_the_same_bits(tmp_path):
    """--cpu-devices 2: each chunk's 16 seeds run 8 per device in the fused pass (ekf); per-seed
    errors equal to one device's to the last bit (as with --chunk, a device's batch of 8 seeds
    can round one entry of 64 differently from a batch of 16). The unfused runner under
    parallel.per_device on two devices: tests/study/test_reproduce.py (its nlpv row)."""
    mc = ["montecarlo", "--estimator", "ekf", "--seeds", "16", "--chunk", "16", "--t-final", "0.1"]
    code = ("import sys\nfrom jaxobs.cli import main\n"
            f"a = {mc!r} + ['--cpu-devices', '2', '--out', sys.argv[1] + '/f.json', "
            "'--save-per-seed', sys.argv[1] + '/f.npz']\n"
            "assert main(a) == 0\n"
            # a seed count the devices do not divide: one device runs it all (the fallback)
            "import jax, jax.numpy as jnp\nfrom jaxobs.parallel import per_device\n"
            "f = jax.jit(lambda a, b: per_device(lambda c, d: c * d.sum(-1), a, b))\n"
            "for s, devs in ((4, 2), (3, 1)):\n"
            "    out = f(jnp.arange(s + 0.0), jnp.ones((s, 2)))\n"
            "    assert len(out.sharding.device_set) == devs, (s, out.sharding)\n"
            "    assert (out == 2 * jnp.arange(s)).all()\n")
    proc = subprocess.run([sys.executable, "-c", code, str(tmp_path)], capture_output=True,
                          text=True, env={**os.environ, "JAX_PLATFORMS": "cpu"})
    assert proc.returncode == 0, proc.stderr
    for name, extra in (("f", []),):
        assert main([*mc, *extra, "--out", str(tmp_path / f"one{name}.json"),
                     "--save-per-seed", str(tmp_path / f"one{name}.npz")]) == 0
        two = json.loads((tmp_path / f"{name}.json").read_text())
        assert two["local_devices"] == 2
        assert json.loads((tmp_path / f"one{name}.json").read_text())["local_devices"] == 1
        np.testing.assert_allclose(np.load(tmp_path / f"{name}.npz")["errors"],
                                   np.load(tmp_path / f"one{name}.npz")["errors"],
                                   rtol=4e-16, atol=0)


def test_cpu_devices_refusals(tmp_path):
    from jaxobs.parallel import use_cpu_devices

    for bad in (0, -2, True):
        with pytest.raises(JaxobsError, match=r"--cpu-devices: expected a positive integer"):
            use_cpu_devices(bad)
    assert use_cpu_devices(None) is None  # JAX already runs here: left as it is
    assert use_cpu_devices(1) == 1  # what it runs on
    with pytest.raises(JaxobsError, match=r"--cpu-devices: JAX already runs .* 1 device"):
        use_cpu_devices(3)
    assert main(["montecarlo", "--estimator", "ekf", "--cpu-devices", "0",
                 "--out", str(tmp_path / "mc.json")]) == 2
    assert not (tmp_path / "mc.json").exists()


def test_cpu_devices_default_is_one_per_core():
    """use_cpu_devices(None) in a fresh process: one device per core it may use; one with
    several processes; left alone where the user chose (XLA_FLAGS)."""
    code = ("import os, jax\nfrom jaxobs.parallel import use_cpu_devices\n"
            "os.environ['XLA_FLAGS'] = '--xla_force_host_platform_device_count=2'\n"
            "assert use_cpu_devices(None) is None\n"
            "del os.environ['XLA_FLAGS']\n"
            "assert use_cpu_devices(None, several_processes=True) == 1\n"
            "jax.config.update('jax_num_cpu_devices', -1)  # no backend yet: as at the start\n"
            "n = use_cpu_devices(None)\n"
            "assert n == len(os.sched_getaffinity(0)) == jax.local_device_count(), n\n")
    env = {k: v for k, v in os.environ.items() if k not in ("JAX_NUM_CPU_DEVICES", "XLA_FLAGS")}
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                          env={**env, "JAX_PLATFORMS": "cpu"})
    assert proc.returncode == 0, proc.stderr
