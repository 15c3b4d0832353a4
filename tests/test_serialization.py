"""Unit tests of etc_gym.agents.serialization on plain SB3 models (CartPole and Example 1): bit-exact
trigger round trips, checkpoint resume equal to SB3's own ``PPO.load`` resume (and an exact
continuation), pickle refusal with live payloads, size limits, schema errors, legacy files.

The etc-gym level (LearnedTrigger, load_trigger, the command line, the 1 GiB member) is in
test_safe_files.py.
"""

from __future__ import annotations

import copy
import io
import json
import pickle
import zipfile
from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest
import torch
from hostile_files import Payload, evil_pth, evil_sb3_zip, rewrite_zip, sb3_bytes
from stable_baselines3 import PPO
from stable_baselines3.common.callbacks import BaseCallback
from stable_baselines3.common.monitor import Monitor
from stable_baselines3.common.utils import LinearSchedule
from stable_baselines3.common.vec_env import DummyVecEnv, VecNormalize

from etc_gym.agents import serialization as sp
from etc_gym.agents.serialization.safe_zip import pickle_reason, read_limited

pytestmark = pytest.mark.faults

torch.set_num_threads(1)

ETC_ENV = "etc_gym:etc_gym/CenterManifoldExample1-v0"
GiB = 1024**3


# ----------------------------------------------------------------------------- helpers


def make_plain_venv(env_id: str = "CartPole-v1", seed: int = 0, n_envs: int = 2, **env_kwargs) -> DummyVecEnv:
    venv = DummyVecEnv([lambda: Monitor(gym.make(env_id, **env_kwargs)) for _ in range(n_envs)])
    venv.seed(seed)
    return venv


def make_venv(env_id: str = "CartPole-v1", seed: int = 0, n_envs: int = 2, **env_kwargs) -> VecNormalize:
    return VecNormalize(make_plain_venv(env_id, seed, n_envs, **env_kwargs))


def make_model(venv, seed: int = 0, learning_rate=3e-4) -> PPO:
    return PPO(
        "MlpPolicy",
        venv,
        n_steps=64,
        batch_size=32,
        n_epochs=2,
        learning_rate=learning_rate,
        seed=seed,
        device="cpu",
        policy_kwargs={"net_arch": [16, 16], "activation_fn": torch.nn.Tanh},
    )


@pytest.fixture(scope="module")
def trained():
    venv = make_venv()
    model = make_model(venv)
    model.learn(256)
    return model, venv


def legacy_trigger_bytes(model, venv, model_zip: bytes | None = None) -> bytes:
    """The layout LearnedTrigger.save (agents/trigger.py) writes today."""
    meta = {
        "format": "etc-gym-ppo-trigger",
        "version": 1,
        "plant": "example1",
        "observation_dim": 4,
        "seed": 0,
        "update_cost": 0.1,
        "train_dt": 0.01,
    }
    norm = io.BytesIO()
    np.savez(norm, mean=venv.obs_rms.mean, var=venv.obs_rms.var, epsilon=venv.epsilon, clip=venv.clip_obs)
    out = io.BytesIO()
    with zipfile.ZipFile(out, "w", zipfile.ZIP_DEFLATED) as z:
        z.writestr("trigger.json", json.dumps(meta))
        z.writestr("model.zip", model_zip if model_zip is not None else sb3_bytes(model))
        z.writestr("normalization.npz", norm.getvalue())
    return out.getvalue()


def outputs(policy, obs: np.ndarray):
    with torch.no_grad():
        o = torch.as_tensor(obs)
        return policy.get_distribution(o).distribution.logits.numpy(), policy.predict_values(o).numpy()


def all_state(model) -> dict[str, np.ndarray]:
    out = {f"policy.{k}": v.detach().numpy().copy() for k, v in model.policy.state_dict().items()}
    for idx, st in model.policy.optimizer.state_dict()["state"].items():
        for k, v in st.items():
            out[f"adam.{idx}.{k}"] = v.detach().numpy().copy()
    return out


def same_state(a, b) -> bool:
    sa, sb = all_state(a), all_state(b)
    return sa.keys() == sb.keys() and all(np.array_equal(sa[k], sb[k]) for k in sa)


# ----------------------------------------------------------------------------- round trips


@pytest.mark.parametrize("env_id,kwargs", [("CartPole-v1", {}), (ETC_ENV, {"horizon": 0.3})])
def test_trigger_round_trip_bit_exact(tmp_path, env_id, kwargs):
    venv = make_venv(env_id, **kwargs)
    model = make_model(venv)
    model.learn(256)
    path = sp.save_trigger_archive(
        tmp_path / "t.zip",
        model,
        {"plant": "p", "seed": 0, "train_dt": 0.01},
        sp.normalization_from_vec_normalize(venv),
    )
    with zipfile.ZipFile(path) as z:
        assert sorted(z.namelist()) == ["normalization.npz", "policy.npz", "trigger.json"]
    loaded = sp.load_trigger_archive(path)
    d = venv.observation_space.shape[0]
    obs = np.random.default_rng(1).normal(size=(500, d)).astype(np.float32) * 3
    for a, b in zip(outputs(model.policy, obs), outputs(loaded.policy, obs)):
        assert a.dtype == b.dtype and np.array_equal(a, b)
    np.testing.assert_array_equal(
        model.predict(obs, deterministic=True)[0], loaded.model.predict(obs, deterministic=True)[0]
    )
    assert np.array_equal(loaded.normalization["mean"], venv.obs_rms.mean)
    assert np.array_equal(loaded.normalization["var"], venv.obs_rms.var)
    assert loaded.normalization["clip"] == venv.clip_obs and loaded.normalization["epsilon"] == venv.epsilon
    assert loaded.plant == "p" and loaded.metadata == {"seed": 0, "train_dt": 0.01} and loaded.observation_dim == d
    assert loaded.settings["policy"]["activation_fn"] == "Tanh" and loaded.settings["policy"]["net_arch"] == [16, 16]


def test_trigger_without_normalization(tmp_path, trained):
    model, _ = trained
    loaded = sp.load_trigger_archive(sp.save_trigger_archive(tmp_path / "t.zip", model.policy, {"plant": "p"}))
    assert loaded.normalization is None


def snapshot_env(vn: VecNormalize) -> VecNormalize:
    """A copy of a running VecNormalize env: the env state our archives cannot hold (test stand-in)."""
    new = VecNormalize(
        copy.deepcopy(vn.venv),
        training=vn.training,
        norm_obs=vn.norm_obs,
        norm_reward=vn.norm_reward,
        clip_obs=vn.clip_obs,
        clip_reward=vn.clip_reward,
        gamma=vn.gamma,
        epsilon=vn.epsilon,
    )
    for name in ("obs_rms", "ret_rms", "returns", "old_obs", "old_reward"):
        setattr(new, name, copy.deepcopy(getattr(vn, name)))
    return new


class SaveAt(BaseCallback):
    """At the rollout start at ``step`` (after the previous update): snapshot env, save both formats, then stop."""

    def __init__(self, step: int, folder: Path) -> None:
        super().__init__()
        self.step, self.folder, self.env_copies, self.stop = step, folder, [], False

    def _on_rollout_start(self) -> None:
        if self.num_timesteps == self.step and not self.stop:
            venv = self.model.get_env()
            self.env_copies = [snapshot_env(venv) for _ in range(4)]
            self.model.save(self.folder / "sb3.zip")
            sp.save_checkpoint_archive(self.folder / "safe.zip", self.model, venv, {"step": self.step})
            self.stop = True

    def _on_step(self) -> bool:
        return not self.stop


@pytest.fixture(scope="module")
def resume_runs(tmp_path_factory):
    """Uninterrupted 512-step run and a 512-step run interrupted at 256 (linear LR schedule)."""
    folder = tmp_path_factory.mktemp("resume")
    lr = LinearSchedule(1e-3, 1e-4, 1.0)
    full = make_model(make_venv(), learning_rate=lr)
    full.learn(512)
    part = make_model(make_venv(), learning_rate=lr)
    cb = SaveAt(256, folder)
    part.learn(512, callback=cb)
    return full, cb, folder


def restore_stats(dst: VecNormalize, src: VecNormalize) -> None:
    dst.obs_rms = copy.deepcopy(src.obs_rms)
    dst.ret_rms = copy.deepcopy(src.ret_rms)


def test_checkpoint_resume_equals_sb3_resume(resume_runs):
    """Our loader reproduces SB3's own PPO.load resume bit for bit (fresh env, force_reset, re-seeded RNGs).

    Each model is loaded right before its own ``learn``: both loaders re-seed the global RNGs, which
    ``learn`` then consumes.
    """
    full, cb, folder = resume_runs
    saved_vn = cb.env_copies[0]
    env_sb3, env_safe = make_venv(), make_venv()
    restore_stats(env_sb3, saved_vn)  # SB3's PPO.save does not hold VecNormalize; etc-gym copies the stats
    sb3 = PPO.load(folder / "sb3.zip", env=env_sb3, device="cpu")
    sb3_before = all_state(sb3)
    sb3.learn(512 - sb3.num_timesteps, reset_num_timesteps=False)
    ck = sp.load_checkpoint_archive(folder / "safe.zip", env_safe)
    safe = ck.model
    assert ck.run_state == {"step": 256}
    assert safe.num_timesteps == 256 and safe._total_timesteps == 512
    assert sb3_before.keys() == all_state(safe).keys()
    assert all(np.array_equal(v, all_state(safe)[k]) for k, v in sb3_before.items())  # weights + Adam state
    assert (
        np.array_equal(env_safe.obs_rms.mean, saved_vn.obs_rms.mean)
        and env_safe.ret_rms.count == saved_vn.ret_rms.count
    )
    safe.learn(512 - safe.num_timesteps, reset_num_timesteps=False)
    for k in ("num_timesteps", "_n_updates", "_total_timesteps", "_current_progress_remaining", "_episode_num"):
        assert getattr(safe, k) == getattr(sb3, k), k
    assert safe.num_timesteps == 512
    assert same_state(safe, sb3)
    assert np.array_equal(env_safe.obs_rms.mean, env_sb3.obs_rms.mean)
    # SB3's own round trip does not continue the uninterrupted run (env reset + RNGs re-seeded on load):
    assert not same_state(sb3, full)


def test_checkpoint_exact_continuation(resume_runs):
    """With the env state kept (same env object) + force_reset=False + restore_rng=True: equals the uninterrupted run."""
    full, cb, folder = resume_runs
    model = sp.load_checkpoint_archive(folder / "safe.zip", cb.env_copies[1], force_reset=False, restore_rng=True).model
    model.learn(512 - model.num_timesteps, reset_num_timesteps=False)
    assert model.num_timesteps == 512 and model._n_updates == full._n_updates
    assert same_state(model, full)
    assert np.array_equal(cb.env_copies[1].obs_rms.mean, full.get_env().obs_rms.mean)
    # SB3 with force_reset=False and the same env state still differs (its load re-seeds the RNGs):
    sb3 = PPO.load(folder / "sb3.zip", env=cb.env_copies[2], device="cpu", force_reset=False)
    sb3.learn(512 - sb3.num_timesteps, reset_num_timesteps=False)
    assert not same_state(sb3, full)


def test_sb3_resume_with_kept_obs_matches_safe(resume_runs):
    """force_reset=False without RNG restore equals SB3's PPO.load(force_reset=False)."""
    _, cb, folder = resume_runs
    a = PPO.load(folder / "sb3.zip", env=snapshot_env(cb.env_copies[3]), device="cpu", force_reset=False)
    a.learn(128, reset_num_timesteps=False)
    b = sp.load_checkpoint_archive(folder / "safe.zip", snapshot_env(cb.env_copies[3]), force_reset=False).model
    b.learn(128, reset_num_timesteps=False)
    assert same_state(a, b)


# ----------------------------------------------------------------------------- pickle refusal


def assert_refused(fn, marker: Path):
    with pytest.raises(sp.PickleRefusedError) as info:
        fn()
    msg = str(info.value)
    assert "allow_pickle=True" in msg and "only for files you trust" in msg
    assert not marker.exists(), "payload executed"
    return msg


def test_payloads_are_live(tmp_path, trained):
    """Sanity: the malicious files really run code through SB3 / torch (so the refusals below mean something)."""
    model, _ = trained
    m1 = tmp_path / "m1"
    (tmp_path / "evil.zip").write_bytes(evil_sb3_zip(model, m1, zipfile.ZIP_DEFLATED))
    try:
        PPO.load(tmp_path / "evil.zip", device="cpu")
    except Exception:
        pass
    assert m1.exists()
    m2 = tmp_path / "m2"
    try:
        torch.load(io.BytesIO(evil_pth(m2)), weights_only=False)
    except Exception:
        pass
    assert m2.exists()


def malicious_files(tmp_path: Path, model, venv, marker: Path) -> dict[str, Path]:
    files = {}
    sb3_evil = evil_sb3_zip(model, marker, zipfile.ZIP_DEFLATED)
    files["sb3_data"] = tmp_path / "sb3_data.zip"
    files["sb3_data"].write_bytes(sb3_evil)
    files["sb3_pth"] = rewrite_zip(sb3_bytes(model), tmp_path / "sb3_pth.zip", replace={"policy.pth": evil_pth(marker)})
    files["legacy"] = tmp_path / "legacy.zip"
    files["legacy"].write_bytes(legacy_trigger_bytes(model, venv, sb3_evil))
    safe = sp.save_trigger_archive(tmp_path / "safe.zip", model, {"plant": "p"})
    files["safe+pth"] = rewrite_zip(safe, tmp_path / "safe_pth.zip", add={"pytorch_variables.pth": evil_pth(marker)})
    files["safe+pkl"] = rewrite_zip(safe, tmp_path / "safe_pkl.zip", add={"extra.pkl": pickle.dumps(Payload(marker))})
    files["safe+data"] = rewrite_zip(safe, tmp_path / "safe_data.zip", add={"data": sb3_evil})
    obj = io.BytesIO()
    np.savez(obj, **{"action_net.weight": np.array([Payload(marker)], dtype=object)})
    files["object_npz"] = rewrite_zip(safe, tmp_path / "obj.zip", replace={"policy.npz": obj.getvalue()})
    files["raw_pickle_json"] = rewrite_zip(
        safe, tmp_path / "rawjson.zip", replace={"trigger.json": pickle.dumps(Payload(marker))}
    )
    files["raw_pickle_npz"] = rewrite_zip(
        safe, tmp_path / "rawnpz.zip", replace={"policy.npz": pickle.dumps(Payload(marker))}
    )
    ck = sp.save_checkpoint_archive(tmp_path / "ck.zip", model, venv, {})
    files["ck+data"] = rewrite_zip(ck, tmp_path / "ck_data.zip", add={"data": sb3_evil})
    files["ck_object_npz"] = rewrite_zip(ck, tmp_path / "ck_obj.zip", replace={"optimizer.npz": obj.getvalue()})
    legacy_ck = io.BytesIO()
    with zipfile.ZipFile(legacy_ck, "w") as z:
        z.writestr(
            "state.json", json.dumps({"format": "etc-gym-ppo-checkpoint", "plant": "p", "seed": 0, "hyperparams": {}})
        )
        z.writestr("model.zip", sb3_evil)
    files["legacy_ck"] = tmp_path / "legacy_ck.zip"
    files["legacy_ck"].write_bytes(legacy_ck.getvalue())
    return files


def test_every_loader_refuses_pickle(tmp_path, trained):
    model, venv = trained
    marker = tmp_path / "MARKER"
    files = malicious_files(tmp_path, model, venv, marker)
    for name, path in files.items():
        if name.startswith("raw_pickle") or "object" in name:
            continue  # content-level cases below
        msg = assert_refused(lambda path=path: sp.load_trigger_archive(path), marker)
        assert "pickle" in msg
        assert_refused(lambda path=path: sp.load_checkpoint_archive(path, make_venv()), marker)
    assert "'data'" in assert_refused(lambda: sp.load_trigger_archive(files["sb3_data"]), marker)
    assert "torch pickle" in assert_refused(lambda: sp.load_trigger_archive(files["safe+pth"]), marker)
    assert "model.zip" in assert_refused(lambda: sp.load_trigger_archive(files["legacy"]), marker)


@pytest.mark.parametrize("case", ["object_npz", "raw_pickle_json", "raw_pickle_npz", "ck_object_npz"])
def test_pickled_contents_refused(tmp_path, trained, case):
    model, venv = trained
    marker = tmp_path / "MARKER"
    path = malicious_files(tmp_path, model, venv, marker)[case]
    loader = (
        (lambda: sp.load_checkpoint_archive(path, make_venv()))
        if case.startswith("ck")
        else (lambda: sp.load_trigger_archive(path))
    )
    with pytest.raises(sp.SafeArchiveError) as info:
        loader()
    assert "pickle" in str(info.value).lower() or "not a readable zip" in str(info.value)
    assert not marker.exists()


def test_opt_in_loads_plain_sb3_zip(tmp_path, trained):
    model, venv = trained
    path = tmp_path / "plain.zip"
    model.save(path)
    with pytest.raises(sp.PickleRefusedError):
        sp.load_trigger_archive(path)
    loaded = sp.load_trigger_archive(path, allow_pickle=True)
    assert loaded.source == "sb3-pickle"
    obs = np.random.default_rng(0).normal(size=(50, 4)).astype(np.float32)
    assert all(np.array_equal(a, b) for a, b in zip(outputs(model.policy, obs), outputs(loaded.policy, obs)))
    ck = sp.load_checkpoint_archive(path, make_venv(), allow_pickle=True)
    assert ck.source == "sb3-pickle" and ck.model.num_timesteps == 256


# ----------------------------------------------------------------------------- size limits (1 GiB members: test_safe_files.py)


def test_total_size_limit(tmp_path, trained):
    model, venv = trained
    path = sp.save_trigger_archive(tmp_path / "t.zip", model, {"plant": "p"}, sp.normalization_from_vec_normalize(venv))
    sizes = [i.file_size for i in zipfile.ZipFile(path).infolist()]
    with pytest.raises(sp.ArchiveTooLargeError, match="max_total_bytes"):
        sp.load_trigger_archive(path, max_member_bytes=max(sizes), max_total_bytes=sum(sizes) - 1)
    with pytest.raises(sp.ArchiveTooLargeError, match="max_member_bytes"):
        sp.load_trigger_archive(path, max_member_bytes=max(sizes) - 1)
    sp.load_trigger_archive(path, max_member_bytes=max(sizes), max_total_bytes=sum(sizes) * 2)


def test_chunked_read_guard():
    with pytest.raises(sp.ArchiveTooLargeError, match="declared size"):
        read_limited(io.BytesIO(bytes(3 << 20)), 1 << 20, 1 << 30, "m", 0, 1 << 30)
    with pytest.raises(sp.ArchiveTooLargeError, match="max_member_bytes"):
        read_limited(io.BytesIO(bytes(3 << 20)), 1 << 30, 2 << 20, "m", 0, 1 << 30)
    with pytest.raises(sp.ArchiveTooLargeError, match="max_total_bytes"):
        read_limited(io.BytesIO(bytes(3 << 20)), 1 << 30, 1 << 30, "m", 1 << 20, 2 << 20)


# ----------------------------------------------------------------------------- schema errors


def tamper_json(src: Path, dst: Path, member: str, edit) -> Path:
    with zipfile.ZipFile(src) as z:
        obj = json.loads(z.read(member))
    obj = edit(obj)
    return rewrite_zip(src, dst, replace={member: obj if isinstance(obj, bytes) else json.dumps(obj).encode()})


def _set(path: tuple, value):
    def edit(obj):
        target = obj
        for k in path[:-1]:
            target = target[k]
        target[path[-1]] = value
        return obj

    return edit


def _del(key):
    def edit(obj):
        del obj[key]
        return obj

    return edit


@pytest.mark.parametrize(
    "edit,pattern",
    [
        (_set(("version",), "1"), r"'version' must be an integer, got string '1'"),
        (_set(("version",), 99), r"format version 99"),
        (_set(("version",), True), r"'version' must be an integer, got boolean"),
        (lambda o: [o], r"must be a JSON object, got a list"),
        (_del("policy"), r"lacks the required key 'policy'"),
        (_set(("format",), "something"), r"'format' is 'something', expected 'etc-gym-ppo-trigger-safe'"),
        (_set(("observation_dim",), 5), r"'low' must be a list of 5"),
        (_set(("action_n",), "2"), r"'action_n' must be an integer"),
        (_set(("policy", "activation_fn"), "os.system"), r"'activation_fn' is 'os.system'; allowed: \["),
        (_set(("policy", "net_arch"), "64,64"), r"'net_arch' must be a list of positive integers"),
        (_set(("policy", "net_arch"), [16, 16, 16]), r"does not match the network"),
        (_set(("policy", "optimizer_class"), "SGD"), r"allowed: \['Adam'\]"),
        (_set(("policy", "ortho_init"), 1), r"'ortho_init' must be true or false"),
        (_set(("metadata",), [1]), r"'metadata' must be a JSON object, got a list"),
        (
            lambda o: json.dumps(o).replace('"log_std_init": 0.0', '"log_std_init": NaN').encode(),
            r"non-finite number NaN",
        ),
    ],
)
def test_trigger_schema_errors(tmp_path, trained, edit, pattern):
    model, venv = trained
    good = sp.save_trigger_archive(tmp_path / "t.zip", model, {"plant": "p"}, sp.normalization_from_vec_normalize(venv))
    bad = tamper_json(good, tmp_path / "bad.zip", "trigger.json", edit)
    with pytest.raises(sp.SchemaError, match=pattern):
        sp.load_trigger_archive(bad)


def _npz(**arrays) -> bytes:
    buf = io.BytesIO()
    np.savez(buf, **arrays)
    return buf.getvalue()


def test_normalization_and_array_errors(tmp_path, trained):
    model, venv = trained
    good = sp.save_trigger_archive(tmp_path / "t.zip", model, {"plant": "p"}, sp.normalization_from_vec_normalize(venv))
    ok = dict(mean=np.zeros(4), var=np.ones(4), epsilon=np.float64(1e-8), clip=np.float64(10.0))
    cases = [
        ({**ok, "mean": np.array([0, np.nan, 0, 0.0])}, r"'mean' contains NaN"),
        ({**ok, "var": np.ones(3)}, r"'var' has shape \(3,\), expected \(4,\)"),
        ({**ok, "var": np.ones(4, dtype=np.float32)}, r"'var' has dtype float32, expected float64"),
        ({**ok, "var": -np.ones(4)}, r"negative"),
        ({k: v for k, v in ok.items() if k != "clip"}, r"lacks array 'clip'"),
        ({**ok, "evil": np.zeros(1)}, r"unexpected arrays \['evil'\]"),
    ]
    for arrays, pattern in cases:
        bad = rewrite_zip(good, tmp_path / "bad.zip", replace={"normalization.npz": _npz(**arrays)})
        with pytest.raises(sp.SchemaError, match=pattern):
            sp.load_trigger_archive(bad)
    weights = {k: v.numpy() for k, v in model.policy.state_dict().items()}
    w64 = {**weights, "action_net.weight": weights["action_net.weight"].astype(np.float64)}
    wshape = {**weights, "action_net.weight": weights["action_net.weight"][:, :3]}
    wmiss = {k: v for k, v in weights.items() if k != "value_net.bias"}
    for arrays, pattern in [
        (w64, "dtype float64, expected float32"),
        (wshape, r"shape \(2, 3\), expected \(2, 16\)"),
        (wmiss, r"missing \['value_net.bias'\]"),
    ]:
        bad = rewrite_zip(good, tmp_path / "bad.zip", replace={"policy.npz": _npz(**arrays)})
        with pytest.raises(sp.SchemaError, match=pattern):
            sp.load_trigger_archive(bad)
    with pytest.raises(sp.SafeArchiveError, match="lacks 'policy.npz'"):
        sp.load_trigger_archive(rewrite_zip(good, tmp_path / "bad.zip", drop=("policy.npz",)))
    with pytest.raises(sp.SafeArchiveError, match=r"unexpected members \['notes.txt'\]"):
        sp.load_trigger_archive(rewrite_zip(good, tmp_path / "bad.zip", add={"notes.txt": b"hi"}))
    (tmp_path / "junk.zip").write_bytes(b"not a zip")
    with pytest.raises(sp.SafeArchiveError, match="not a readable zip"):
        sp.load_trigger_archive(tmp_path / "junk.zip")
    with pytest.raises(sp.SafeArchiveError, match="no such file"):
        sp.load_trigger_archive(tmp_path / "missing.zip")


@pytest.mark.parametrize(
    "edit,pattern",
    [
        (_set(("progress", "num_timesteps"), "256"), r"'num_timesteps' must be an integer"),
        (
            _set(("algorithm", "learning_rate"), {"type": "cosine"}),
            r"'type' is 'cosine'; allowed: \['constant', 'linear'\]",
        ),
        (_set(("algorithm", "gamma"), None), r"'gamma' must be a number, got null"),
        (_set(("optimizer", "param_groups"), {}), r"'param_groups' must be a list of 1 objects, got object"),
        (
            lambda o: (o["optimizer"]["param_groups"][0].update(params=[0, 1]), o)[1],
            r"'params' must be the list of parameter indices",
        ),
        (lambda o: (o["optimizer"]["param_groups"][0].update(lr="big"), o)[1], r"'lr' must be a number, got string"),
        (_set(("vec_normalize", "clip_obs"), 5.0), r"VecNormalize settings differ"),
        (_set(("rng", "python"), [3, [1, 2], None]), r"list of 625 integers"),
    ],
)
def test_checkpoint_schema_errors(tmp_path, trained, edit, pattern):
    model, venv = trained
    good = sp.save_checkpoint_archive(tmp_path / "c.zip", model, venv, {"a": 1})
    bad = tamper_json(good, tmp_path / "bad.zip", "checkpoint.json", edit)
    with pytest.raises(sp.SchemaError, match=pattern):
        sp.load_checkpoint_archive(bad, make_venv(), restore_rng=True)


def test_checkpoint_env_mismatch(tmp_path, trained):
    model, venv = trained
    good = sp.save_checkpoint_archive(tmp_path / "c.zip", model, venv, {})
    with pytest.raises(sp.SafeArchiveError, match="has none"):
        sp.load_checkpoint_archive(good, make_plain_venv())
    with pytest.raises(ValueError, match="[Ss]pace"):
        sp.load_checkpoint_archive(good, make_venv(ETC_ENV, horizon=0.3))


def test_save_refuses_unstorable(tmp_path, trained):
    model, _ = trained
    with pytest.raises(sp.SchemaError, match="JSON"):
        sp.save_trigger_archive(tmp_path / "t.zip", model, {"plant": "p", "bad": float("nan")})
    m = PPO("MlpPolicy", make_venv(), n_steps=64, batch_size=32, learning_rate=lambda p: 1e-3 * p, device="cpu")
    with pytest.raises(sp.SchemaError, match="cannot be stored without pickle"):
        sp.save_checkpoint_archive(tmp_path / "c.zip", m, m.get_env(), {})


# ----------------------------------------------------------------------------- legacy conversion


def test_convert_legacy_trigger(tmp_path, trained):
    model, venv = trained
    old = tmp_path / "old.zip"
    old.write_bytes(legacy_trigger_bytes(model, venv))
    with pytest.raises(sp.PickleRefusedError):
        sp.load_trigger_archive(old)
    legacy = sp.load_trigger_archive(old, allow_pickle=True)
    assert legacy.source == "legacy-pickle"
    new = sp.convert_legacy_trigger(old, tmp_path / "new.zip")
    with zipfile.ZipFile(new) as z:
        assert not any(pickle_reason(n) for n in z.namelist())
    loaded = sp.load_trigger_archive(new)
    obs = np.random.default_rng(2).normal(size=(200, 4)).astype(np.float32)
    assert all(np.array_equal(a, b) for a, b in zip(outputs(model.policy, obs), outputs(loaded.policy, obs)))
    assert loaded.plant == "example1"
    assert loaded.metadata["update_cost"] == 0.1 and loaded.metadata["train_dt"] == 0.01
    assert np.array_equal(loaded.normalization["mean"], venv.obs_rms.mean)
    with pytest.raises(sp.SafeArchiveError, match="not a legacy"):
        sp.convert_legacy_trigger(new, tmp_path / "again.zip")


def test_safe_load_path_never_unpickles(tmp_path, trained, monkeypatch):
    """Loading the safe formats works with every unpickling entry point disabled."""
    import cloudpickle

    model, venv = trained
    t = sp.save_trigger_archive(tmp_path / "t.zip", model, {"plant": "p"}, sp.normalization_from_vec_normalize(venv))
    c = sp.save_checkpoint_archive(tmp_path / "c.zip", model, venv, {"k": [1, 2]})

    def forbidden(*args, **kwargs):
        raise AssertionError("unpickling on the safe load path")

    for owner, name in [
        (pickle, "loads"),
        (pickle, "load"),
        (pickle, "Unpickler"),
        (torch, "load"),
        (cloudpickle, "loads"),
        (cloudpickle, "load"),
    ]:
        monkeypatch.setattr(owner, name, forbidden)
    sp.load_trigger_archive(t)
    ck = sp.load_checkpoint_archive(c, make_venv(), restore_rng=True, force_reset=False)
    assert ck.run_state == {"k": [1, 2]}


def test_legacy_checkpoint_with_opt_in(tmp_path, trained):
    model, venv = trained
    norm = io.BytesIO()
    np.savez(
        norm,
        obs_mean=venv.obs_rms.mean,
        obs_var=venv.obs_rms.var,
        obs_count=np.array(venv.obs_rms.count),
        ret_mean=venv.ret_rms.mean,
        ret_var=venv.ret_rms.var,
        ret_count=np.array(venv.ret_rms.count),
    )
    path = tmp_path / "legacy_ck.zip"
    with zipfile.ZipFile(path, "w") as z:
        z.writestr("state.json", json.dumps({"format": "etc-gym-ppo-checkpoint", "plant": "p", "seed": 0}))
        z.writestr("model.zip", sb3_bytes(model))
        z.writestr("normalization.npz", norm.getvalue())
    with pytest.raises(sp.PickleRefusedError):
        sp.load_checkpoint_archive(path, make_venv())
    env = make_venv()
    ck = sp.load_checkpoint_archive(path, env, allow_pickle=True)
    assert ck.source == "legacy-pickle" and ck.run_state == {"plant": "p", "seed": 0}
    assert ck.model.num_timesteps == 256 and np.array_equal(env.obs_rms.mean, venv.obs_rms.mean)
    assert same_state(ck.model, model)
