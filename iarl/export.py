"""The policy net as ONNX (`iarl export CHECKPOINT --onnx policy.onnx`), and a runner that flies the file.

The graph is one decision of pi_theta for a batch of N drones: the conv encoder, one LSTM step and the mean
head, with the LSTM state as explicit inputs and outputs, so any runtime carries it between calls:

    inputs   depth (N, 30, 45) float32   depth in metres / depth_max, clipped to [0, 1]
             features (N, 120) float32   the two-hot binned features (iarl.sim.sensors; layout in metadata)
             h, c (N, 128) float32       the LSTM state before this frame (zeros at an episode's start)
    outputs  mu (N, 2)                   the mean action (pitch, roll) in [-1, 1]
             log_std (2,)                log sigma of pi_theta's Gaussian (the mean is flown by SL / DAgger)
             h_out, c_out (N, 128)       the state after this frame

In window mode (`seq_mode` in the metadata) the policy's output at step t is the LSTM run from a zero state
over frames t-24..t, so a caller steps the same graph over the window from zeros each decision
(`OnnxPolicyRunner` does). The value net is not exported: the file flies, it does not train.

Everything a flight needs besides the graph is in the model's metadata_props (`METADATA_KEYS`): the
observation layout, the action scaling (`max_tilt_rad` per unit action, actions clipped to [-1, 1]), the
sequence mode, the weights version and algorithm, the simulated world (`sim`) and the source file's sha256.

Exported with torch's TorchScript exporter (`dynamo=False`): the dynamo exporter, torch 2.13's default, needs
onnxscript and onnx-ir besides and gives the same graph here; this one needs torch alone (onnx is used to
write the metadata and check the model).
"""

from __future__ import annotations

import dataclasses
import hashlib
import io
import json
import os
import tempfile
import warnings
import zipfile
from collections import deque
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from iarl.config import (
    DEPTH_H,
    DEPTH_W,
    FEATURE_NAMES,
    N_BINS,
    N_FEATURES,
    SEQ_LEN,
    SEQ_MODES,
    ModelConfig,
    SimConfig,
)

FORMAT = "iarl-policy-onnx/1"
OPSET = 17
INPUTS = ("depth", "features", "h", "c")
OUTPUTS = ("mu", "log_std", "h_out", "c_out")
METADATA_KEYS = (
    "format",
    "iarl_version",
    "depth_shape",
    "depth_max_m",
    "n_features",
    "feature_layout",
    "lstm_hidden",
    "action",
    "action_clip",
    "max_tilt_rad",
    "max_raw_action",
    "seq_mode",
    "seq_len",
    "weights_version",
    "algo",
    "policy_mode",
    "sim",
    "source",
    "source_sha256",
)


class ExportError(ValueError):
    """A file that cannot be read or exported: the message is one line, what is wrong and what to do."""


# --- reading a policy: a learner checkpoint or a study pair's final weights ------------------------------------


@dataclass
class PolicySource:
    """The weights of a trained ActorCritic and what is known of the run that trained them."""

    path: Path
    kind: str  # "checkpoint" (.pt) | "npz" (a pair's final_weights.npz)
    weights: dict[str, np.ndarray]  # the whole ActorCritic, float32, by parameter name
    version: int | None  # None: not recorded beside an .npz
    algo: str | None
    seq_mode: str | None  # from the run's config.json; None where there is none
    sim: list[str] | None  # the run's --sim overrides, from its config.json
    sha256: str


def load_policy(path: str | os.PathLike) -> PolicySource:
    """Read `path`: a learner checkpoint (.pt, verified by `iarl.algos.load_checkpoint` against the model) or a
    study pair's `final_weights.npz` (float16; `iarl.report.load_weights_npz`). The run's `config.json` (beside
    an .npz, or the run folder above `checkpoints/latest.pt`) gives the sequence mode and world when present;
    an .npz's version is the last of its pair's versions.jsonl. Raises ExportError (one line)."""
    from iarl.policy.model import ActorCritic

    path = Path(path)
    if path.suffix.lower() == ".onnx":
        raise ExportError(
            f"{path} is already ONNX: pass the checkpoint (.pt) or final_weights.npz it came from"
        )
    if not os.path.lexists(path):  # a folder or a dangling symlink: load_checkpoint / _read_npz say which
        raise ExportError(f"{path} not found: pass <run-dir>/checkpoints/latest.pt or a final_weights.npz")
    model = ActorCritic(ModelConfig())
    if path.suffix.lower() == ".npz":
        weights = _read_npz(path)
        try:
            model.load_weights(weights)  # names, shapes and finiteness, as an actor checks them
        except ValueError as e:
            raise ExportError(f"{path} does not hold this policy's weights: {e}") from None
        run = _run_config(path.parent)
        version = _last_version(path.parent / "versions.jsonl")
        algo = run.get("algo") or _pair_algo(path.parent)
        kind = "npz"
    else:
        from iarl.algos import CheckpointError, load_checkpoint

        try:
            ckpt = load_checkpoint(path, model=model)
        except CheckpointError as e:
            raise ExportError(str(e)) from None
        weights = {k: v.detach().cpu().numpy().astype(np.float32) for k, v in ckpt["state"]["model"].items()}
        run = _run_config(path.parent.parent)
        version = int(ckpt["extra"].get("version", 0))
        algo = ckpt.get("algo") or run.get("algo")
        kind = "checkpoint"
    seq_mode, sim = run.get("seq_mode"), run.get("sim")
    return PolicySource(
        path=path,
        kind=kind,
        weights=weights,
        version=version,
        algo=algo if isinstance(algo, str) else None,
        # a hand-edited config.json is no reason to fail: what is not a mode or a list of overrides is unknown
        seq_mode=seq_mode if seq_mode in SEQ_MODES else None,
        sim=sim if isinstance(sim, list) and all(isinstance(x, str) for x in sim) else None,
        sha256=hashlib.sha256(path.read_bytes()).hexdigest(),
    )


def _read_npz(path: Path) -> dict[str, np.ndarray]:
    from iarl.report import load_weights_npz

    # np.load reads a file that is not a zip as a pickle, and its refusal advises loading it unsafely: say what
    # the file is instead
    if not path.is_file():
        raise ExportError(f"{path} cannot be read (not a regular file)")
    if not zipfile.is_zipfile(path):
        raise ExportError(f"{path} is not an .npz of weights (not a zip archive)")
    try:
        return load_weights_npz(path)
    except (OSError, ValueError, zipfile.BadZipFile, EOFError) as e:  # truncated, object arrays, bad members
        text = " ".join(str(e).split())[:100]
        raise ExportError(f"{path} is not an .npz of weights ({type(e).__name__}: {text})") from None


def _run_config(folder: Path) -> dict[str, Any]:
    """The `iarl up` flags the run recorded (config.json's "args"); {} where there is no readable one."""
    try:
        data = json.loads((folder / "config.json").read_text())
    except (OSError, ValueError):
        return {}
    args = data.get("args") if isinstance(data, dict) else None
    return args if isinstance(args, dict) else {}


def _last_version(versions: Path) -> int | None:
    """The pair's last weights version (versions.jsonl); None where it records none."""
    from iarl.report import last_version

    version = last_version(versions, default=-1) if versions.is_file() else -1
    return version if version >= 0 else None


def _pair_algo(folder: Path) -> str | None:
    try:
        done = json.loads((folder / "done.json").read_text())
    except (OSError, ValueError):
        return None
    return done.get("algo") if isinstance(done, dict) else None


# --- the graph -------------------------------------------------------------------------------------------------


def _step_module(policy):
    """PolicyNet as one decision with explicit LSTM state (the module docstring's inputs and outputs)."""
    from torch import nn

    class PolicyStep(nn.Module):
        def __init__(self) -> None:
            super().__init__()
            self.policy = policy

        def forward(self, depth, features, h, c):
            emb = self.policy.encoder(depth, features)
            out, (h1, c1) = self.policy.lstm(emb.unsqueeze(1), (h.unsqueeze(0), c.unsqueeze(0)))
            return self.policy.mean(out[:, -1]), self.policy.log_std, h1.squeeze(0), c1.squeeze(0)

    return PolicyStep().eval()


def feature_layout(sim: SimConfig) -> list[dict[str, Any]]:
    """The 120 features as `iarl.sim.sensors.Sensors.encode` lays them out: 20 two-hot bins per scalar, bin
    centres spanning [lo, hi], in FEATURE_NAMES order."""
    ranges = {
        "vel_fwd": (-sim.vel_range, sim.vel_range, "m/s"),
        "vel_right": (-sim.vel_range, sim.vel_range, "m/s"),
        "us_left": (0.0, sim.ultrasonic_max, "m"),
        "us_front": (0.0, sim.ultrasonic_max, "m"),
        "us_right": (0.0, sim.ultrasonic_max, "m"),
        "goal_angle": (-np.pi, np.pi, "rad, + to the right"),
    }
    return [
        {
            "name": n,
            "offset": i * N_BINS,
            "bins": N_BINS,
            "lo": ranges[n][0],
            "hi": ranges[n][1],
            "unit": ranges[n][2],
        }
        for i, n in enumerate(FEATURE_NAMES)
    ]


def metadata(source: PolicySource, seq_mode: str, sim: SimConfig) -> dict[str, str]:
    """The metadata_props of an export of `source` (every value a string, as ONNX stores them)."""
    from importlib.metadata import PackageNotFoundError, version

    from iarl.algorithms import policy_mode
    from iarl.trajectory import MAX_RAW_ACTION

    try:
        iarl_version = version("iarl")
    except PackageNotFoundError:
        iarl_version = "unknown"
    return {
        "format": FORMAT,
        "iarl_version": iarl_version,
        "depth_shape": f"{DEPTH_H},{DEPTH_W}",
        "depth_max_m": repr(sim.depth_max),
        "n_features": str(N_FEATURES),
        "feature_layout": json.dumps(feature_layout(sim)),
        "lstm_hidden": str(ModelConfig().lstm_hidden),
        "action": "pitch,roll",
        "action_clip": "-1,1",
        "max_tilt_rad": repr(sim.max_tilt),
        "max_raw_action": repr(MAX_RAW_ACTION),
        "seq_mode": seq_mode,
        "seq_len": str(SEQ_LEN),
        "weights_version": "" if source.version is None else str(source.version),
        "algo": source.algo or "",
        "policy_mode": policy_mode("auto", source.algo),
        "sim": json.dumps(dataclasses.asdict(sim)),
        "source": source.path.name,
        "source_sha256": source.sha256,
    }


def export_onnx(
    source: PolicySource, out: str | os.PathLike, seq_mode: str = "chunk", sim: SimConfig | None = None
) -> tuple[dict[str, str], dict[str, Any]]:
    """Write `source`'s policy net to `out` as ONNX and return (its metadata, `verify`'s check). Atomic: a temp
    file, checked against torch (`verify`), then renamed over `out`. Needs the `export` extra (onnx,
    onnxruntime)."""
    import onnx
    import torch

    from iarl.policy.model import ActorCritic, check_seq_mode

    check_seq_mode(seq_mode)
    sim = sim or SimConfig()
    model = ActorCritic(ModelConfig()).eval()
    model.load_weights(source.weights)
    step = _step_module(model.policy)
    hidden = model.cfg.lstm_hidden
    example = (
        torch.zeros(1, DEPTH_H, DEPTH_W),
        torch.zeros(1, N_FEATURES),
        torch.zeros(1, hidden),
        torch.zeros(1, hidden),
    )
    buf = io.BytesIO()
    with warnings.catch_warnings():
        # the exporter's notices (legacy exporter; a shape read as a constant, which it is: 30 x 45 frames;
        # its LSTM batch-size advice, followed: h and c are inputs)
        warnings.simplefilter("ignore")
        torch.onnx.export(
            step,
            example,
            buf,
            dynamo=False,
            input_names=list(INPUTS),
            output_names=list(OUTPUTS),
            dynamic_axes={name: {0: "N"} for name in (*INPUTS, "mu", "h_out", "c_out")},
            opset_version=OPSET,
        )
    proto = onnx.load_from_string(buf.getvalue())
    _name_outputs(proto, OUTPUTS)
    meta = metadata(source, seq_mode, sim)
    for k, v in meta.items():
        proto.metadata_props.add(key=k, value=v)
    proto.doc_string = (
        "iarl policy: depth (N,30,45), features (N,120), h, c (N,hidden) -> mu (N,2), log_std (2,), h_out, c_out; "
        "metadata_props give the observation layout, action scaling and sequence mode (iarl/export.py)"
    )
    onnx.checker.check_model(proto)
    out = Path(out)
    fd, tmp = tempfile.mkstemp(prefix=out.name + ".", suffix=".tmp", dir=out.parent)
    try:
        with os.fdopen(fd, "wb") as f:
            f.write(proto.SerializeToString())
        check = verify(source, tmp)  # before the rename: a wrong export never lands at `out`
        os.replace(tmp, out)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise
    return meta, check


def _name_outputs(proto, names: tuple[str, ...]) -> None:
    """Give every graph output its name: the exporter cannot rename an output that is a weight (log_std comes
    straight from an initializer), so such an output gets an Identity node of the wanted name."""
    from onnx import helper

    for out, name in zip(proto.graph.output, names, strict=True):
        if out.name != name:
            proto.graph.node.append(helper.make_node("Identity", [out.name], [name], name=f"{name}_identity"))
            out.name = name


# --- flying the file -------------------------------------------------------------------------------------------


def read_metadata(path: str | os.PathLike) -> dict[str, str]:
    """The metadata_props of an exported policy; ExportError unless it is one (`FORMAT`)."""
    session = _session(path)
    return _checked_metadata(session, Path(path))


def _session(path: str | os.PathLike, threads: int = 1):
    try:
        import onnxruntime as ort
    except ImportError:
        raise ExportError(
            "flying an .onnx policy needs onnxruntime: pip install -c constraints.txt -e '.[export]'"
        ) from None
    path = Path(path)
    if not path.is_file():
        raise ExportError(
            f"{path} not found (or not a file): write one with `iarl export CHECKPOINT --onnx {path}`"
        )
    opts = ort.SessionOptions()
    # batch-1 inference: a second thread only waits at every op's barrier (as PolicyRunner's one_thread)
    opts.intra_op_num_threads = threads
    opts.inter_op_num_threads = 1
    opts.log_severity_level = 3  # errors only: its notices are not the user's business
    try:
        return ort.InferenceSession(str(path), opts, providers=["CPUExecutionProvider"])
    except Exception as e:  # onnxruntime raises its own exception types for an unreadable model
        text = " ".join(str(e).split())[:120]
        raise ExportError(f"{path} is not a readable ONNX model ({type(e).__name__}: {text})") from None


def _checked_metadata(session, path: Path) -> dict[str, str]:
    meta = dict(session.get_modelmeta().custom_metadata_map)
    if meta.get("format") != FORMAT:
        raise ExportError(
            f"{path} is not an iarl policy export (metadata format {meta.get('format')!r}, want {FORMAT})"
        )
    names_in = [i.name for i in session.get_inputs()]
    names_out = [o.name for o in session.get_outputs()]
    if names_in != list(INPUTS) or names_out != list(OUTPUTS):
        raise ExportError(
            f"{path} has inputs {names_in} and outputs {names_out}, want {list(INPUTS)} -> {list(OUTPUTS)}"
        )
    if meta.get("seq_mode") not in SEQ_MODES:
        raise ExportError(f"{path}: unknown seq_mode {meta.get('seq_mode')!r} in its metadata")
    return meta


class OnnxPolicyRunner:
    """`PolicyRunner`'s flying interface over an exported policy, run by ONNX Runtime: `reset()`,
    `step(depth, features, rng, deterministic)`, `chunk_start_state()`, `context()`, `sigma`, `mode`.

    A step draws its noise exactly as PolicyRunner's does (the same generator calls, `sample_gaussian`), so a
    seeded test flies the same actions within float rounding. The export holds no value net: the state rows of
    `chunk_start_state` are the policy's (h, c) only, which serves the tests; it does not make training chunks.
    """

    def __init__(self, path: str | os.PathLike, threads: int = 1) -> None:
        self.path = Path(path)
        self.session = _session(self.path, threads)
        self.metadata = _checked_metadata(self.session, self.path)
        self.mode = self.metadata["seq_mode"]
        self.hidden_size = int(self.metadata["lstm_hidden"])
        self.window = int(self.metadata.get("seq_len") or SEQ_LEN)
        version = self.metadata.get("weights_version", "")
        self.version = int(version) if version.lstrip("-").isdigit() else 0
        self.algo = self.metadata.get("algo") or None
        self._log_std: np.ndarray | None = None
        self.reset()

    @property
    def sigma(self) -> np.ndarray:
        if self._log_std is None:
            self._run(
                np.zeros((1, DEPTH_H, DEPTH_W), np.float32),
                np.zeros((1, N_FEATURES), np.float32),
                *self._zero(),
            )
        return np.exp(self._log_std).astype(np.float32)

    def _zero(self) -> tuple[np.ndarray, np.ndarray]:
        return np.zeros((1, self.hidden_size), np.float32), np.zeros((1, self.hidden_size), np.float32)

    def reset(self) -> None:
        """Start of an episode: zero LSTM state, empty window history."""
        self._h, self._c = self._zero()
        self._ctx_depth: deque[np.ndarray] = deque(maxlen=self.window - 1)
        self._ctx_feat: deque[np.ndarray] = deque(maxlen=self.window - 1)

    def chunk_start_state(self) -> np.ndarray:
        """(2, hidden): the policy's h, c before the next step (chunk mode); (0, hidden) in window mode."""
        if self.mode != "chunk":
            return np.zeros((0, self.hidden_size), np.float32)
        return np.concatenate([self._h, self._c]).astype(np.float32)

    def context(self) -> tuple[np.ndarray, np.ndarray]:
        """Window mode: the up to 24 frames of this episode before the next step (depth, features)."""
        if self.mode != "window" or not self._ctx_depth:
            return np.zeros((0, DEPTH_H, DEPTH_W), np.float32), np.zeros((0, N_FEATURES), np.float32)
        return np.stack(self._ctx_depth), np.stack(self._ctx_feat)

    def _run(
        self, depth: np.ndarray, features: np.ndarray, h: np.ndarray, c: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        mu, log_std, h1, c1 = self.session.run(None, {"depth": depth, "features": features, "h": h, "c": c})
        self._log_std = np.asarray(log_std, np.float64)
        return mu, h1, c1

    def step(
        self,
        depth: np.ndarray,
        features: np.ndarray,
        rng: Any = None,
        deterministic: bool = False,
    ) -> tuple[np.ndarray, float, np.ndarray]:
        """One decision. Returns (raw action float32[2], its log-prob, mean float32[2]), as PolicyRunner.step."""

        from iarl.policy.model import draw_eps, sample_gaussian

        d = np.ascontiguousarray(depth, np.float32).reshape(1, DEPTH_H, DEPTH_W)
        f = np.ascontiguousarray(features, np.float32).reshape(1, N_FEATURES)
        if self.mode == "chunk":
            mu, self._h, self._c = self._run(d, f, self._h, self._c)
        else:  # the LSTM from zeros over the window, one frame at a time
            h, c = self._zero()
            for dd, ff in zip([*self._ctx_depth, d[0]], [*self._ctx_feat, f[0]], strict=True):
                mu, h, c = self._run(dd[None], ff[None], h, c)
            self._ctx_depth.append(d[0].copy())
            self._ctx_feat.append(f[0].copy())
        eps = None if deterministic else draw_eps(rng)
        action, logp, mu32 = sample_gaussian(np.asarray(mu[0], np.float64), self._log_std, eps)
        return action, float(logp), mu32


VERIFY_TOLERANCE = 1e-5  # |mu| differences above this are not float rounding: the export is wrong


def verify(source: PolicySource, path: str | os.PathLike, steps: int = 30, seed: int = 0) -> dict[str, Any]:
    """Step the torch PolicyRunner (deterministic) and the exported file side by side over `steps` random
    observations, carrying the LSTM state; ExportError if their means differ by more than VERIFY_TOLERANCE.
    Returns {"steps", "max_abs_mu_diff"}."""
    from iarl.policy.model import PolicyRunner, one_thread

    onnx_runner = OnnxPolicyRunner(path)
    torch_runner = PolicyRunner(ModelConfig(), onnx_runner.mode, weights=source.weights)
    rng = np.random.default_rng(seed)
    worst = 0.0
    with one_thread(), warnings.catch_warnings():
        # torch's notice, once per process, that oneDNN's TF32 needs an Intel GPU: nothing to do with this check
        warnings.filterwarnings("ignore", message="TF32 acceleration", category=UserWarning)
        for _ in range(steps):
            depth = rng.random((DEPTH_H, DEPTH_W), dtype=np.float32)
            features = rng.random(N_FEATURES, dtype=np.float32)
            _, _, mu_t = torch_runner.step(depth, features, deterministic=True)
            _, _, mu_o = onnx_runner.step(depth, features, deterministic=True)
            worst = max(worst, float(np.max(np.abs(mu_t.astype(np.float64) - mu_o))))
    if not worst <= VERIFY_TOLERANCE:
        raise ExportError(
            f"{path}: ONNX Runtime's mean action differs from torch's by {worst:.2e}: export refused"
        )
    return {"steps": steps, "max_abs_mu_diff": worst}
