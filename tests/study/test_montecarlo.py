"""The Monte Carlo study: JSON fields, independence of chunking, divergence counted, the registry,
and the ``jaxobs montecarlo`` command."""

import json

import numpy as np
import pytest

from jaxobs import JaxobsError
from jaxobs.cli import main
from jaxobs.design.io import save_design
from jaxobs.estimators.nlpv import paper_gains_design
from jaxobs.metrics import error_summary
from jaxobs.simulate import paper_scenario, simulate
from jaxobs.study import montecarlo as MC
from jaxobs.systems.two_link_arm import arm_nlpv


def unstable_design():
    """L = -300 [I; 0]: output injection that pushes the angle errors away (x1.43 per step)."""
    d = paper_gains_design(arm_nlpv())
    return d.replace(L=(-300.0 * np.vstack([np.eye(2), np.zeros((2, 2))]),
                        *(0 * Lj for Lj in d.L[1:])), method="unstable test gain")


def test_json_fields_and_chunking_do_not_change_the_numbers():
    a = MC.montecarlo("ekf", seeds=5, t_final=6.0, chunk=2)
    b = MC.montecarlo("ekf", seeds=5, t_final=6.0, chunk=5)
    for key in ("estimator", "seeds", "dt", "t_final", "noise", "windows", "diverged",
                "wall_seconds", "ns_per_seed_step"):
        assert key in a
    assert (a["estimator"], a["seeds"], a["dt"], a["t_final"], a["noise"]) == \
        ("ekf", 5, 1e-3, 6.0, "paper")
    assert list(a["windows"]) == ["0-6", "5-6"]
    for w in a["windows"]:
        for stat in ("mean", "std", "median"):
            assert len(a["windows"][w][stat]) == 4
            np.testing.assert_allclose(a["windows"][w][stat], b["windows"][w][stat],
                                       rtol=1e-12, atol=0)
    assert a["diverged"] == 0 and a["ns_per_seed_step"] > 0 and a["wall_seconds"] > 0
    json.dumps(a)  # plain JSON


def test_unstable_gain_diverges_and_is_counted():
    sc = paper_scenario(noise_maps="shared", t_final=3.0)
    tr = simulate(sc, 3)
    t_hat, x_hat, extra = MC.run_estimator_on_truth("nlpv", sc, tr.t, tr.y, tr.u,
                                                    design=unstable_design(), solver="heun",
                                                    allow_unverified=True)
    summary = error_summary(t_hat, np.asarray(tr.x), x_hat, windows=((0.0, 3.0),))
    assert summary["diverged"] == 3 and summary["diverged_seeds"] == [0, 1, 2]
    assert np.all(np.isnan(summary["windows"]["0-3"]["median"]))
    assert extra["design"]["method"] == "unstable test gain"


def test_registry_takes_new_estimators():
    calls = {}

    def prepare(scenario, t, u, *, design=None, study=None, chunk=1, scale=1.0):
        calls["chunk"] = chunk

        def run(y):  # "estimate" the angles by the measurements, velocities by 0
            y = np.asarray(y)
            return t, scale * np.concatenate([y, np.zeros_like(y)], axis=-1)

        return MC.Prepared(run, {"kind": "test"})

    MC.register_estimator("measured-angles", prepare, description="test entry")
    try:
        sc = paper_scenario(t_final=0.5)
        tr = simulate(sc, 3)
        t_hat, x_hat, extra = MC.run_estimator_on_truth("measured-angles", sc, tr.t, tr.y,
                                                        tr.u, chunk=2, scale=1.0)
        assert x_hat.shape == (3, 501, 4) and calls["chunk"] == 2 and extra["kind"] == "test"
        np.testing.assert_array_equal(x_hat[..., :2], np.asarray(tr.y))
    finally:
        del MC.ESTIMATORS["measured-angles"]
    with pytest.raises(JaxobsError, match="estimator: expected one of"):
        MC.run_estimator_on_truth("kalman", sc, tr.t, tr.y, tr.u)
    with pytest.raises(JaxobsError, match="needs a design"):
        MC.run_estimator_on_truth("nlpv", sc, tr.t, tr.y, tr.u)
    with pytest.raises(JaxobsError, match="unknown option"):
        MC.run_estimator_on_truth("ekf", sc, tr.t, tr.y, tr.u, gain=3)


def test_cli_writes_the_json(tmp_path, capsys):
    out = tmp_path / "mc.json"
    per_seed = tmp_path / "per_seed.npz"
    rc = main(["montecarlo", "--estimator", "ekf", "--seeds", "3", "--t-final", "1",
               "--chunk", "2", "--save-per-seed", str(per_seed), "--out", str(out)])
    assert rc == 0
    data = json.loads(out.read_text())
    assert data["seeds"] == 3 and data["noise"] == "paper" and list(data["windows"]) == ["0-1"]
    saved = np.load(per_seed)
    assert saved["errors"].shape == (3, 1, 4) and saved["seeds"].tolist() == [0, 1, 2]
    assert saved["windows"].tolist() == ["0-1"] and not saved["diverged"].any()
    np.testing.assert_allclose(np.median(saved["errors"][:, 0], axis=0),
                               data["windows"]["0-1"]["median"], rtol=1e-15)
    assert [p.name for p in tmp_path.iterdir()].count("per_seed.npz") == 1
    assert not [p for p in tmp_path.iterdir() if "tmp" in p.name]
    assert "\r" not in capsys.readouterr().err  # no progress bar off a terminal


def test_cli_nlpv_with_a_design_file_and_bad_input(tmp_path, capsys):
    design = tmp_path / "d.json"
    save_design(unstable_design(), design)
    out = tmp_path / "mc.json"
    rc = main(["montecarlo", "--estimator", "nlpv", "--seeds", "2", "--t-final", "2",
               "--design", str(design), "--solver", "heun", "--noise-maps", "shared",
               "--allow-unverified-design", "--out", str(out)])
    assert rc == 0
    data = json.loads(out.read_text())
    assert data["diverged"] == 2 and data["noise_maps"] == "shared"
    assert data["design"]["source"] == str(design) and data["design"]["allowed_unverified"]
    assert main(["montecarlo", "--estimator", "nlpv", "--seeds", "2", "--design",
                 str(tmp_path / "missing.json"), "--out", str(out)]) == 2
    assert "does not exist" in capsys.readouterr().err
    assert main(["montecarlo", "--estimator", "ekf", "--seeds", "0", "--out", str(out)]) == 2
    assert main(["montecarlo", "--estimator", "ekf", "--noise", "none", "--out",
                 str(out)]) == 2


def test_mhe_weighting_recorded_and_a_too_long_horizon_refused_before_work(tmp_path, capsys):
    out = tmp_path / "mc.json"
    assert main(["montecarlo", "--estimator", "mhe", "--seeds", "1", "--t-final", "0.3",
                 "--out", str(out)]) == 2
    assert "--horizon: a window of 10 steps" in capsys.readouterr().err
    sc = paper_scenario(t_final=1.0)
    t = np.linspace(0.0, 1.0, 1001)
    for weighting in ("paper", None):
        prep = MC.prepare_estimator("mhe", sc, t, chunk=1, weighting=weighting, horizon=5)
        assert prep.extra["mhe"]["weighting"] == (weighting or "noise-model")


def test_streamed_statistics_equal_the_whole_batch_path():
    sc = paper_scenario(t_final=6.0)
    res = MC.montecarlo("ekf", seeds=5, scenario=sc, chunk=2, per_seed=True, trajectories=[3])
    tr = simulate(sc, 5)
    t_hat, x_hat, _ = MC.run_estimator_on_truth("ekf", sc, tr.t, tr.y, tr.u)
    ref = error_summary(t_hat, np.asarray(tr.x), x_hat, windows=((0.0, 6.0), (5.0, 6.0)))
    assert res["per_seed"]["windows"] == ["0-6", "5-6"] and res["generator"] == "philox"
    for i, w in enumerate(res["per_seed"]["windows"]):
        np.testing.assert_allclose(res["per_seed"]["errors"][:, i], ref["per_seed"][w],
                                   rtol=1e-12, atol=0)
        for stat in ("mean", "std", "median"):
            np.testing.assert_allclose(res["windows"][w][stat], ref["windows"][w][stat],
                                       rtol=1e-12, atol=0)
    t3, x3, xh3 = res["trajectories"][3]
    np.testing.assert_array_equal(x3, np.asarray(tr.x[3]))
    np.testing.assert_allclose(xh3, x_hat[3], rtol=1e-12, atol=1e-12)


def test_streamed_errors_on_an_estimator_with_a_coarser_grid():
    def prepare(scenario, t, u, *, design=None, study=None, chunk=1):
        def run(y):  # every 10th sample: the angles measured, the velocities 0
            y = np.asarray(y)[:, ::10]
            return np.asarray(t)[::10], np.concatenate([y, np.zeros_like(y)], axis=-1)

        return MC.Prepared(run, {})

    MC.register_estimator("coarse-test", prepare)
    try:
        sc = paper_scenario(t_final=6.0)  # the simulation compiled for the tests above
        res = MC.montecarlo("coarse-test", seeds=3, scenario=sc, chunk=2, per_seed=True,
                            windows=((0.0, 1.0),))
    finally:
        del MC.ESTIMATORS["coarse-test"]
    tr = simulate(sc, 3)
    y = np.asarray(tr.y)[:, ::10]
    ref = error_summary(np.asarray(tr.t)[::10], np.asarray(tr.x)[:, ::10],
                        np.concatenate([y, np.zeros_like(y)], axis=-1), windows=((0.0, 1.0),))
    np.testing.assert_allclose(res["per_seed"]["errors"][:, 0], ref["per_seed"]["0-1"],
                               rtol=1e-12, atol=0)


@pytest.mark.parametrize("windows", [None, ((0.1, 0.3),)])  # covering window or not
def test_fused_pass_gives_the_numbers_of_simulate_estimate_and_metrics(windows):
    kw = dict(seeds=3, t_final=0.3, chunk=2, per_seed=True, windows=windows)
    a = MC.montecarlo("ekf", fuse=True, **kw)
    b = MC.montecarlo("ekf", fuse=False, **kw)
    assert a["fused"] and "fused" not in b and a["estimator_seconds"] is None
    assert a["pass_seconds"] > 0 and b["pass_seconds"] is None
    np.testing.assert_allclose(a["per_seed"]["errors"], b["per_seed"]["errors"], rtol=1e-12,
                               atol=0)
    np.testing.assert_array_equal(a["per_seed"]["diverged"], b["per_seed"]["diverged"])
    assert MC.fusable("ekf", paper_scenario()) and not MC.fusable("nlpv", paper_scenario())
    assert not MC.fusable("ekf", paper_scenario(), trajectories=[0])
    assert not MC.fusable("ekf", paper_scenario(generator="threefry"))
    builtin = MC.ESTIMATORS["ekf"]
    MC.register_estimator("ekf", lambda *a, **k: None)  # a user's replacement is never fused
    try:
        assert not MC.fusable("ekf", paper_scenario())
    finally:
        MC.ESTIMATORS["ekf"] = builtin


def test_default_chunk_per_device_and_the_fused_pass_sized_without_trajectories(monkeypatch):
    import jax

    import jaxobs.memory

    sc = paper_scenario()  # 15 s at 1 ms
    monkeypatch.setattr(jax, "local_device_count", lambda: 2)
    assert MC.default_chunk("ekf", sc, 4000) == 2 * MC.FUSED_CHUNK_PER_DEVICE
    assert MC.default_chunk("ekf", sc, 5) == 6  # each device its 3 seeds, one padded
    assert MC.default_chunk("ekf", sc, 4500) == 900  # 5 even chunks, none padded
    assert MC.default_chunk("ekf", sc, 4001) == 802  # 5 chunks, 9 seeds padded
    assert MC.default_chunk("ekf", sc, 4000, fuse=False) == MC.DEFAULT_CHUNK
    assert MC.default_chunk("ekf", sc, 4000, trajectories=[0]) == MC.DEFAULT_CHUNK
    assert MC.default_chunk("nlpv", sc, 7) == 7
    # 1000 seeds: 2.4 GB of trajectories unfused, ~12 MB in the fused pass
    monkeypatch.setattr(jaxobs.memory, "available_bytes", lambda: 100_000_000)
    with pytest.raises(JaxobsError, match=r"--chunk: 1000 needs about 2\.4 GB .*100\.0 MB"):
        MC.check_size(sc, 4000, 1000, 2, names={"chunk": "--chunk"})
    MC.check_size(sc, 4000, 1000, 2, fused=True)
    assert MC.fused_chunk_bytes(sc, 1000, 2) < 15e6
