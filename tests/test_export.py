"""`iarl export CHECKPOINT --onnx`: the ONNX policy runs in ONNX Runtime to the torch policy's means over a flown
episode, carries its LSTM state as inputs and outputs, and says in its metadata how to feed and scale it; `iarl
eval` flies .pt, .npz and .onnx alike."""

from __future__ import annotations

import hashlib
import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

ort = pytest.importorskip("onnxruntime")
pytest.importorskip("onnx")

from iarl.config import DEPTH_H, DEPTH_W, N_FEATURES, AlgoConfig, ModelConfig, SimConfig  # noqa: E402
from iarl.export import (  # noqa: E402
    FORMAT,
    INPUTS,
    OUTPUTS,
    OnnxPolicyRunner,
    export_onnx,
    load_policy,
    read_metadata,
)
from iarl.policy.model import PolicyRunner  # noqa: E402
from iarl.report import load_weights_npz  # noqa: E402

pytestmark = pytest.mark.usefixtures("one_torch_thread")

VERSION = 7
TOL = 1e-5  # the bound on |mu_onnx - mu_torch|
HIDDEN = ModelConfig().lstm_hidden


@pytest.fixture(scope="module")
def run_dir(tmp_path_factory) -> Path:
    """A run folder as `iarl up` leaves it: checkpoints/latest.pt, config.json, versions.jsonl, and the pair's
    float16 final_weights.npz. The mean head is drawn large so the policy's means move over an episode (a fresh
    head starts them near 0, where any export would match)."""
    from iarl.algos import make_algorithm, save_checkpoint

    root = tmp_path_factory.mktemp("run")
    algo = make_algorithm("iarl", ModelConfig(), AlgoConfig(), seed=3)
    w = algo.model.export_weights()
    rng = np.random.default_rng(0)
    w["policy.mean_head.weight"] = rng.normal(0.0, 0.3, w["policy.mean_head.weight"].shape).astype(np.float32)
    w["policy.mean_head.bias"] = np.array([0.4, -0.2], np.float32)
    algo.model.load_weights(w)
    save_checkpoint(root / "checkpoints" / "latest.pt", algo, {"version": VERSION, "algo": "iarl"})
    args = {"algo": "iarl", "seq_mode": "chunk", "sim": ["collision_penalty=30"]}
    (root / "config.json").write_text(json.dumps({"args": args}))
    (root / "versions.jsonl").write_text("".join(json.dumps({"version": v}) + "\n" for v in (5, 6, VERSION)))
    np.savez_compressed(
        root / "final_weights.npz",
        **{k: v.astype(np.float16) for k, v in algo.model.export_weights().items()},
    )
    return root


@pytest.fixture(scope="module")
def exported(run_dir: Path, tmp_path_factory) -> dict[str, Path]:
    out = tmp_path_factory.mktemp("onnx")
    paths = {}
    for name, src in (("pt", run_dir / "checkpoints" / "latest.pt"), ("npz", run_dir / "final_weights.npz")):
        paths[name] = out / f"{name}.onnx"
        export_onnx(load_policy(src), paths[name], seq_mode="chunk", sim=SimConfig(max_tilt=0.2))
    return paths


def _torch_runner(run_dir: Path, kind: str, mode: str = "chunk") -> PolicyRunner:
    if kind == "npz":
        return PolicyRunner(ModelConfig(), mode, weights=load_weights_npz(run_dir / "final_weights.npz"))
    return PolicyRunner(
        ModelConfig(), mode, weights=load_policy(run_dir / "checkpoints" / "latest.pt").weights
    )


def _fly(runner: PolicyRunner, steps: int = 150) -> tuple[list[dict], np.ndarray]:
    """One episode of NavigationEnv flown by the torch policy's mean: the observations and its means."""
    from iarl.sim import scenarios as scen
    from iarl.sim.env import NavigationEnv

    scene = scen.subset(scen.generate(), "test")[0]
    env = NavigationEnv(SimConfig(max_steps=steps), [scene])
    try:
        obs, _ = env.reset(seed=0, options={"scene": scene})
        runner.reset()
        frames, mus = [], []
        while True:
            action, _, mu = runner.step(obs["depth"], obs["features"], deterministic=True)
            frames.append({k: v.copy() for k, v in obs.items()})
            mus.append(mu)
            obs, _, terminated, truncated, _ = env.step(action)
            if terminated or truncated:
                return frames, np.array(mus)
    finally:
        env.close()


@pytest.mark.parametrize("kind", ["pt", "npz"])
def test_onnx_runtime_gives_the_torch_policys_means_over_a_flown_episode(run_dir, exported, kind) -> None:
    frames, mu_torch = _fly(_torch_runner(run_dir, kind))
    assert len(frames) >= 20 and float(np.std(mu_torch)) > 1e-2  # a real flight with means that move
    session = ort.InferenceSession(str(exported[kind]), providers=["CPUExecutionProvider"])
    h = np.zeros((1, HIDDEN), np.float32)
    c = np.zeros((1, HIDDEN), np.float32)
    mu_onnx = []
    for obs in frames:  # step by step, carrying (h, c) from one call to the next
        mu, log_std, h, c = session.run(
            None, {"depth": obs["depth"][None], "features": obs["features"][None], "h": h, "c": c}
        )
        assert mu.shape == (1, 2) and log_std.shape == (2,) and h.shape == c.shape == (1, HIDDEN)
        mu_onnx.append(mu[0])
    assert float(np.max(np.abs(np.array(mu_onnx) - mu_torch))) <= TOL


def test_the_graph_takes_a_batch_of_drones_and_gives_log_std(run_dir, exported) -> None:
    from iarl.policy.model import ActorCritic

    session = ort.InferenceSession(str(exported["pt"]), providers=["CPUExecutionProvider"])
    rng = np.random.default_rng(1)
    n = 3
    feeds = {
        "depth": rng.random((n, DEPTH_H, DEPTH_W), dtype=np.float32),
        "features": rng.random((n, N_FEATURES), dtype=np.float32),
        "h": rng.normal(size=(n, HIDDEN)).astype(np.float32),
        "c": rng.normal(size=(n, HIDDEN)).astype(np.float32),
    }
    mu, log_std, h1, c1 = session.run(None, feeds)
    import torch

    model = ActorCritic(ModelConfig()).eval()
    model.load_weights(load_policy(run_dir / "checkpoints" / "latest.pt").weights)
    pol = model.policy
    with torch.no_grad():
        t = {k: torch.from_numpy(v) for k, v in feeds.items()}
        out, (th, tc) = pol.lstm(
            pol.encoder(t["depth"], t["features"]).unsqueeze(1), (t["h"][None], t["c"][None])
        )
        tmu = pol.mean(out[:, -1]).numpy()
    assert mu.shape == (n, 2) and np.max(np.abs(mu - tmu)) <= TOL
    assert np.max(np.abs(h1 - th[0].numpy())) <= TOL and np.max(np.abs(c1 - tc[0].numpy())) <= TOL
    assert np.array_equal(log_std, pol.log_std.detach().numpy())


def test_inputs_outputs_and_metadata_say_how_to_feed_and_scale_it(run_dir, exported) -> None:
    session = ort.InferenceSession(str(exported["pt"]), providers=["CPUExecutionProvider"])
    ins = {i.name: i.shape for i in session.get_inputs()}
    outs = {o.name: o.shape for o in session.get_outputs()}
    assert list(ins) == list(INPUTS) and list(outs) == list(OUTPUTS)
    assert ins["depth"][1:] == [DEPTH_H, DEPTH_W] and ins["features"][1:] == [N_FEATURES]
    assert ins["h"][1:] == ins["c"][1:] == [HIDDEN] and isinstance(ins["depth"][0], str)  # N is free
    assert outs["mu"][1:] == [2] and outs["log_std"] == [2]
    meta = read_metadata(exported["pt"])
    ckpt = run_dir / "checkpoints" / "latest.pt"
    assert meta["format"] == FORMAT
    assert meta["depth_shape"] == "30,45" and meta["n_features"] == "120" and meta["depth_max_m"] == "10.0"
    assert meta["max_tilt_rad"] == "0.2"  # the world it was exported for, not the default 0.1
    assert meta["action"] == "pitch,roll" and meta["action_clip"] == "-1,1"
    assert meta["seq_mode"] == "chunk" and meta["weights_version"] == str(VERSION)
    assert meta["algo"] == "iarl" and meta["policy_mode"] == "sample"
    assert meta["source_sha256"] == hashlib.sha256(ckpt.read_bytes()).hexdigest()
    layout = json.loads(meta["feature_layout"])
    assert [f["offset"] for f in layout] == [0, 20, 40, 60, 80, 100] and {f["bins"] for f in layout} == {20}
    assert json.loads(meta["sim"])["max_tilt"] == 0.2
    # the npz's version is the last of its pair's versions.jsonl
    assert read_metadata(exported["npz"])["weights_version"] == str(VERSION)


@pytest.mark.parametrize("mode", ["chunk", "window"])
def test_the_onnx_runner_flies_as_the_policy_runner_samples_included(run_dir, tmp_path, mode) -> None:
    path = tmp_path / f"{mode}.onnx"
    export_onnx(load_policy(run_dir / "checkpoints" / "latest.pt"), path, seq_mode=mode)
    torch_runner, onnx_runner = _torch_runner(run_dir, "pt", mode), OnnxPolicyRunner(path)
    assert onnx_runner.mode == mode and onnx_runner.version == VERSION and onnx_runner.algo == "iarl"
    assert np.allclose(onnx_runner.sigma, torch_runner.sigma)
    obs_rng = np.random.default_rng(2)
    for episode in range(2):
        torch_runner.reset()
        onnx_runner.reset()
        rng_t, rng_o = np.random.default_rng([episode, 9]), np.random.default_rng([episode, 9])
        for _ in range(30):  # past the 25-frame window, so window mode drops frames as the torch runner does
            depth = obs_rng.random((DEPTH_H, DEPTH_W), dtype=np.float32)
            feats = obs_rng.random(N_FEATURES, dtype=np.float32)
            a_t, logp_t, mu_t = torch_runner.step(depth, feats, rng_t)
            a_o, logp_o, mu_o = onnx_runner.step(depth, feats, rng_o)
            assert np.max(np.abs(mu_t - mu_o)) <= TOL and np.max(np.abs(a_t - a_o)) <= TOL
            assert abs(logp_t - logp_o) <= 1e-4
        if mode == "chunk":
            assert np.allclose(
                onnx_runner.chunk_start_state(), torch_runner.chunk_start_state()[:2], atol=TOL
            )


def _iarl(*argv: str, cwd: Path) -> subprocess.CompletedProcess:
    return subprocess.run(
        [sys.executable, "-m", "iarl.cli", *argv], capture_output=True, text=True, timeout=300, cwd=cwd
    )


def _error_lines(stderr: str) -> list[str]:
    return [ln for ln in stderr.splitlines() if ln.strip() and not ln.startswith("pybullet build time")]


def test_iarl_export_writes_the_run_s_mode_and_world_and_checks_itself(run_dir, tmp_path) -> None:
    out = tmp_path / "policy.onnx"
    r = _iarl(
        "export", str(run_dir / "checkpoints" / "latest.pt"), "--onnx", str(out), "--json", cwd=tmp_path
    )
    assert r.returncode == 0, r.stderr
    report = json.loads(r.stdout)
    assert report["check"]["max_abs_mu_diff"] <= TOL and report["check"]["steps"] > 0
    meta = read_metadata(out)
    assert meta == report["metadata"]
    # no --sim, no --seq-mode: the run's config.json says (collision_penalty=30, chunk)
    assert json.loads(meta["sim"])["collision_penalty"] == 30 and meta["seq_mode"] == "chunk"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["policy.onnx"]  # no temp file left beside it


@pytest.mark.parametrize(
    ("argv", "needle"),
    [
        (["missing.pt"], "not found"),
        (["garbage.npz"], "not a zip archive"),
        (["garbage.pt"], "not an iarl checkpoint"),
        (["already.onnx"], "already ONNX"),
    ],
)
def test_iarl_export_refuses_what_it_cannot_read_in_one_line(tmp_path, argv, needle) -> None:
    for name in ("garbage.npz", "garbage.pt", "already.onnx"):
        (tmp_path / name).write_bytes(b"not a policy\n")
    r = _iarl("export", *argv, "--onnx", "out.onnx", cwd=tmp_path)
    lines = _error_lines(r.stderr)
    assert r.returncode == 2 and len(lines) == 1 and needle in lines[0], r.stderr
    assert lines[0].startswith("iarl export: error: ") and "Traceback" not in r.stderr
    assert not (tmp_path / "out.onnx").exists()


@pytest.mark.slow
def test_iarl_eval_flies_pt_npz_and_onnx(run_dir, exported, tmp_path, default_gate) -> None:
    def evaluate(path: Path) -> dict:
        r = _iarl("eval", str(path), "--scenes", "1", "--eval-policy", "mean", "--json", cwd=tmp_path)
        assert r.returncode == 0, r.stderr
        return json.loads(r.stdout[r.stdout.index("{") :])  # after pybullet's banner

    pt, npz, onnx = (
        evaluate(run_dir / "checkpoints" / "latest.pt"),
        evaluate(run_dir / "final_weights.npz"),
        evaluate(exported["pt"]),
    )
    assert pt["version"] == onnx["version"] == npz["version"] == VERSION
    # the same policy flown by its mean: the same flights, whichever runtime computes the means
    for test in ("per_scene_nt", "per_scene_iat"):
        for a, b in zip(pt[test], onnx[test], strict=True):
            assert a["steps"] == b["steps"] and a["collision"] == b["collision"]
            assert abs(a["reward"] - b["reward"]) <= 1e-3 * max(1.0, abs(a["reward"]))
    assert npz["n_scenes"] == 1 and len(npz["per_scene_nt"]) == 1


def test_iarl_eval_of_an_onnx_in_another_sequence_mode_says_which_to_pass(
    run_dir, exported, tmp_path
) -> None:
    r = _iarl("eval", str(exported["pt"]), "--seq-mode", "window", "--scenes", "1", cwd=tmp_path)
    lines = _error_lines(r.stderr)
    assert r.returncode == 2 and lines == [
        f"iarl eval: error: {exported['pt']} was exported in chunk mode: pass --seq-mode chunk"
    ]
