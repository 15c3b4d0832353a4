"""Trigger files and checkpoints that cannot run code: hostile files are refused by every
loading path, in the library and on the command line, and their payload never runs.

The malicious files are built here with a harmless payload that creates a marker file when it is
unpickled; a sanity test shows the payloads are live (SB3's ``PPO.load`` and ``torch.load`` run
them).  Also: the member size limit (a 1 GiB zero member refused before decompression), schema
errors, bit-exact round trips, the one-time conversion of old trigger files, and the ``error: ...``
exit 2 of the command line for each case.
"""

from __future__ import annotations

import io
import json
import pickle
import zipfile
import zlib
from pathlib import Path

import numpy as np
import pytest
import torch
from cli_helpers import assert_user_error
from hostile_files import Payload, evil_pth, evil_sb3_zip, rewrite_zip, sb3_bytes
from stable_baselines3 import PPO

from etc_gym.agents import LearnedTrigger, PickleRefusedError, TriggerFileError, convert_trigger, load_trigger
from etc_gym.agents import serialization as sz
from etc_gym.agents.checkpoint import RunState, load_checkpoint, read_run_state, save_checkpoint
from etc_gym.agents.hyperparams import hyperparams_for
from etc_gym.envs.etc_env import EventTriggeredEnv
from etc_gym.plants import get_plant

pytestmark = pytest.mark.faults

torch.set_num_threads(1)

EXAMPLE1 = get_plant("example1")
GiB = 1 << 30


# ----------------------------------------------------------------------------- file builders


def old_trigger_bytes(model_zip: bytes, mean: np.ndarray, var: np.ndarray) -> bytes:
    """The layout ``LearnedTrigger.save`` wrote before this format (etc-gym 0.x): trigger.json + model.zip + npz."""
    meta = {
        "format": "etc-gym-ppo-trigger",
        "version": 1,
        "plant": "example1",
        "observation_dim": 8,
        "seed": 0,
        "update_cost": 0.01,
        "train_dt": 0.01,
    }
    norm = io.BytesIO()
    np.savez(norm, mean=mean, var=var, epsilon=1e-8, clip=10.0)
    out = io.BytesIO()
    with zipfile.ZipFile(out, "w", zipfile.ZIP_DEFLATED) as z:
        z.writestr("trigger.json", json.dumps(meta))
        z.writestr("model.zip", model_zip)
        z.writestr("normalization.npz", norm.getvalue())
    return out.getvalue()


def old_checkpoint_bytes(model_zip: bytes) -> bytes:
    """The old checkpoint layout (state.json + SB3 model.zip) with a valid run state."""
    hp = hyperparams_for(EXAMPLE1).with_overrides(total_timesteps=128, n_envs=1, n_steps=64, batch_size=64)
    state = RunState(plant="example1", seed=0, hyperparams=hp.to_dict())
    out = io.BytesIO()
    with zipfile.ZipFile(out, "w") as z:
        z.writestr("state.json", json.dumps({"format": "etc-gym-ppo-checkpoint", **state.to_dict()}))
        z.writestr("model.zip", model_zip)
    return out.getvalue()


class _RepeatCompressor:
    """Deflates a stream of identical blocks by repeating one fully flushed block (a valid deflate stream)."""

    def __init__(self, block: bytes) -> None:
        c = zlib.compressobj(9, zlib.DEFLATED, -15)
        self.block = block
        self.chunk = c.compress(block) + c.flush(zlib.Z_FULL_FLUSH)

    def compress(self, data: bytes) -> bytes:
        assert data == self.block
        return self.chunk

    def flush(self) -> bytes:
        return zlib.compressobj(9, zlib.DEFLATED, -15).flush()  # the final empty block


def with_zero_member(members: dict[str, bytes], name: str, size: int = GiB) -> bytes:
    """A zip of ``members`` plus ``name``: ``size`` zero bytes, about 1 MB compressed (built in well under a second)."""
    block = bytes(1 << 20)
    buf = io.BytesIO()
    with zipfile.ZipFile(buf, "w", zipfile.ZIP_DEFLATED) as z:
        for member, blob in members.items():
            z.writestr(member, blob)
        with z.open(name, "w", force_zip64=True) as f:
            f._compressor = _RepeatCompressor(block)  # type: ignore[attr-defined]
            for _ in range(size // len(block)):
                f.write(block)
    return buf.getvalue()


# ----------------------------------------------------------------------------- fixtures


@pytest.fixture(scope="module")
def model():
    """An (untrained) Example 1 PPO model: enough for loading, refusing and round trips."""
    return PPO(
        "MlpPolicy",
        EventTriggeredEnv(EXAMPLE1),
        n_steps=64,
        batch_size=64,
        seed=0,
        device="cpu",
        policy_kwargs={"net_arch": [16, 16], "activation_fn": torch.nn.Tanh},
    )


@pytest.fixture(scope="module")
def stats():
    rng = np.random.default_rng(0)
    return rng.normal(size=8), rng.uniform(0.5, 2.0, size=8)


@pytest.fixture(scope="module")
def safe_trigger(model, stats, tmp_path_factory) -> Path:
    mean, var = stats
    trigger = LearnedTrigger(model, EXAMPLE1, mean, var, metadata={"update_cost": 0.01, "seed": 0, "train_dt": 0.01})
    return trigger.save(tmp_path_factory.mktemp("safe") / "trigger.zip")


@pytest.fixture
def hostile(tmp_path, model, stats, safe_trigger):
    """Malicious trigger files and checkpoints in ``tmp_path``, all carrying the payload; returns (files, marker)."""
    marker = tmp_path / "MARKER"
    evil = evil_sb3_zip(model, marker)
    files: dict[str, Path] = {}
    files["sb3_serialized"] = tmp_path / "sb3_serialized.zip"
    files["sb3_serialized"].write_bytes(evil)
    files["sb3_pth"] = rewrite_zip(sb3_bytes(model), tmp_path / "sb3_pth.zip", replace={"policy.pth": evil_pth(marker)})
    files["old_trigger"] = tmp_path / "old_trigger.zip"
    files["old_trigger"].write_bytes(old_trigger_bytes(evil, *stats))
    files["safe+pth"] = rewrite_zip(safe_trigger, tmp_path / "safe_pth.zip", add={"extra.pth": evil_pth(marker)})
    files["safe+pkl"] = rewrite_zip(
        safe_trigger, tmp_path / "safe_pkl.zip", add={"x.pkl": pickle.dumps(Payload(marker))}
    )
    files["safe+data"] = rewrite_zip(safe_trigger, tmp_path / "safe_data.zip", add={"data": evil})
    files["raw_pickle_json"] = rewrite_zip(
        safe_trigger, tmp_path / "raw.zip", replace={"trigger.json": pickle.dumps(Payload(marker))}
    )
    obj = io.BytesIO()
    np.savez(obj, **{"action_net.weight": np.array([Payload(marker)], dtype=object)})
    files["object_npz"] = rewrite_zip(safe_trigger, tmp_path / "obj.zip", replace={"policy.npz": obj.getvalue()})
    checkpoints = {"old_checkpoint": old_checkpoint_bytes(evil)}
    good_ck = sz.save_checkpoint_archive(tmp_path / "good_ck.zip", model, None, {})
    checkpoints["checkpoint+data"] = rewrite_zip(good_ck, tmp_path / "ck.zip", add={"data": evil}).read_bytes()
    checkpoints["checkpoint+pth"] = rewrite_zip(
        good_ck, tmp_path / "ck.zip", add={"pytorch_variables.pth": evil_pth(marker)}
    ).read_bytes()
    for name, blob in checkpoints.items():
        run = tmp_path / name
        run.mkdir()
        (run / "checkpoint.zip").write_bytes(blob)
        files[name] = run / "checkpoint.zip"
    return files, marker


TRIGGER_CASES = ("sb3_serialized", "sb3_pth", "old_trigger", "safe+pth", "safe+pkl", "safe+data")
CHECKPOINT_CASES = ("old_checkpoint", "checkpoint+data", "checkpoint+pth")


# ----------------------------------------------------------------------------- pickled files are refused


def test_payloads_are_live(tmp_path, model):
    """Sanity: the malicious files really run code through SB3 and torch, so the refusals below mean something."""
    marker = tmp_path / "live"
    (tmp_path / "evil.zip").write_bytes(evil_sb3_zip(model, marker))
    try:
        PPO.load(tmp_path / "evil.zip", device="cpu")
    except Exception:
        pass
    assert marker.exists()
    marker.unlink()
    try:
        torch.load(io.BytesIO(evil_pth(marker)), weights_only=False)
    except Exception:
        pass
    assert marker.exists()


def test_load_trigger_refuses_every_pickled_file(hostile):
    files, marker = hostile
    for name in TRIGGER_CASES + CHECKPOINT_CASES:
        with pytest.raises(PickleRefusedError) as info:
            load_trigger(files[name], plant=EXAMPLE1)
        message = str(info.value)
        assert isinstance(info.value, TriggerFileError) and isinstance(info.value, ValueError)
        assert "pickled data" in message and "--allow-pickle" in message and "only for files you trust" in message
        assert not marker.exists(), f"payload of {name} executed"
    assert "convert-trigger" in str(pytest.raises(PickleRefusedError, load_trigger, files["old_trigger"]).value)
    for name in ("raw_pickle_json", "object_npz"):  # pickled bytes inside members of the new layout
        with pytest.raises(TriggerFileError, match="(?i)pickle"):
            load_trigger(files[name])
    assert not marker.exists()


def test_checkpoint_loaders_refuse_every_pickled_file(hostile, model):
    files, marker = hostile
    for name in CHECKPOINT_CASES + TRIGGER_CASES:
        with pytest.raises(PickleRefusedError):
            read_run_state(files[name])
        with pytest.raises(PickleRefusedError):
            load_checkpoint(files[name], model.get_env())
    assert not marker.exists()


def test_evaluate_refuses_every_pickled_file(hostile, cli):
    files, marker = hostile
    for name in TRIGGER_CASES + ("raw_pickle_json", "object_npz"):
        assert_user_error(cli("evaluate", "--model", str(files[name]), "--no-sweep", "--no-progress"), "pickle")
        assert not marker.exists(), f"payload of {name} executed"
    # A plain SB3 zip with the plant named: still refused without the opt-in.
    for name in ("sb3_serialized", "sb3_pth"):
        assert_user_error(
            cli("evaluate", "--model", str(files[name]), "--plant", "example1", "--no-sweep", "--no-progress"),
            "pickled data",
            "--allow-pickle",
        )
    assert not marker.exists()
    assert not any(p.name == "evaluation" for p in files["sb3_serialized"].parent.iterdir())


def test_resume_refuses_every_pickled_checkpoint(hostile, cli):
    files, marker = hostile
    for name in CHECKPOINT_CASES:
        run = files[name].parent
        before = sorted(p.name for p in run.iterdir())
        assert_user_error(cli("train", "--resume", "--out", str(run), "--no-progress", "--no-sweep"), "pickled data")
        assert not marker.exists(), f"payload of {name} executed"
        assert sorted(p.name for p in run.iterdir()) == before  # refused before any work: nothing written


def test_plain_sb3_zip_opens_only_with_the_opt_in(tmp_path, model):
    path = tmp_path / "plain.zip"
    model.save(path)
    with pytest.raises(PickleRefusedError):
        load_trigger(path, plant=EXAMPLE1)
    trigger = load_trigger(path, plant=EXAMPLE1, allow_pickle=True)
    assert trigger.metadata["source"] == "sb3" and trigger.obs_mean is None
    obs = np.random.default_rng(1).normal(size=(50, 8)).astype(np.float32)
    with torch.no_grad():
        expected = model.policy.get_distribution(torch.as_tensor(obs)).distribution.probs[:, 1].numpy()
    np.testing.assert_array_equal(trigger.update_probability(obs), expected.astype(np.float64))
    with pytest.raises(TriggerFileError, match="say which plant"):
        load_trigger(path, allow_pickle=True)


def test_safe_files_load_with_every_unpickler_disabled(tmp_path, model, safe_trigger, monkeypatch):
    import cloudpickle

    state = RunState("example1", 0, hyperparams_for(EXAMPLE1).to_dict())  # a run state is checked whole on load
    checkpoint = save_checkpoint(tmp_path / "ck.zip", model, None, state)

    def forbidden(*args, **kwargs):
        raise AssertionError("unpickling on the safe load path")

    for owner, name in [(pickle, "loads"), (pickle, "load"), (pickle, "Unpickler"), (torch, "load")]:
        monkeypatch.setattr(owner, name, forbidden)
    for name in ("loads", "load"):
        monkeypatch.setattr(cloudpickle, name, forbidden)
    load_trigger(safe_trigger)
    assert read_run_state(checkpoint).plant == "example1"
    assert load_checkpoint(checkpoint, model.get_env()).state.seed == 0


# ----------------------------------------------------------------------------- size limits


def _track_opens(monkeypatch) -> list[str]:
    opened: list[str] = []
    real_open = zipfile.ZipFile.open

    def spy(self, name, *args, **kwargs):
        opened.append(name if isinstance(name, str) else name.filename)
        return real_open(self, name, *args, **kwargs)

    monkeypatch.setattr(zipfile.ZipFile, "open", spy)
    return opened


def test_gib_zero_member_is_refused_before_decompression(tmp_path, safe_trigger, monkeypatch, cli):
    with zipfile.ZipFile(safe_trigger) as z:
        members = {"trigger.json": z.read("trigger.json"), "normalization.npz": z.read("normalization.npz")}
    bomb = tmp_path / "bomb.zip"
    bomb.write_bytes(with_zero_member(members, "policy.npz"))
    assert bomb.stat().st_size < 2 * 1024**2
    with zipfile.ZipFile(bomb) as z:
        assert z.getinfo("policy.npz").file_size == GiB
    inner = rewrite_zip(safe_trigger, tmp_path / "inner.zip", replace={"policy.npz": with_zero_member({}, "x.npy")})
    opened = _track_opens(monkeypatch)
    with pytest.raises(sz.ArchiveTooLargeError, match="1073741824 bytes.*before decompression"):
        load_trigger(bomb)
    assert "policy.npz" not in opened
    assert_user_error(cli("evaluate", "--model", str(bomb), "--no-progress"), "before decompression")
    # The same inside an .npz member (a zip in the zip) and in a checkpoint (refused before the env is built).
    with pytest.raises(sz.ArchiveTooLargeError, match="x.npy"):
        load_trigger(inner)
    assert "x.npy" not in opened
    run = tmp_path / "run"
    run.mkdir()
    ck = sz.save_checkpoint_archive(
        tmp_path / "ck.zip", PPO("MlpPolicy", EventTriggeredEnv(EXAMPLE1), device="cpu"), None, {}
    )
    with zipfile.ZipFile(ck) as z:
        members = {n: z.read(n) for n in z.namelist() if n != "optimizer.npz"}
    (run / "checkpoint.zip").write_bytes(with_zero_member(members, "optimizer.npz"))
    assert_user_error(cli("train", "--resume", "--out", str(run), "--no-progress"), "before decompression")


# ----------------------------------------------------------------------------- schema errors


def tamper_json(src: Path, dst: Path, member: str, edit) -> Path:
    with zipfile.ZipFile(src) as z:
        obj = json.loads(z.read(member))
    obj = edit(obj)
    return rewrite_zip(src, dst, replace={member: obj if isinstance(obj, bytes) else json.dumps(obj).encode()})


def _set(key, value):
    def edit(obj):
        obj[key] = value
        return obj

    return edit


@pytest.mark.parametrize(
    "edit,pattern",
    [
        (_set("version", "1"), "'version' must be an integer, got string '1'"),
        (_set("version", 99), "format version 99"),
        (lambda o: [o], "must be a JSON object, got a list"),
        (_set("plant", 3), "'plant' must be a string"),
        (lambda o: {**o, "policy": {**o["policy"], "activation_fn": "os.system"}}, "'activation_fn' is 'os.system'"),
        (lambda o: json.dumps(o).replace('"log_std_init": 0.0', '"log_std_init": NaN').encode(), "non-finite number"),
    ],
)
def test_trigger_json_schema_errors(tmp_path, safe_trigger, cli, edit, pattern):
    bad = tamper_json(safe_trigger, tmp_path / "bad.zip", "trigger.json", edit)
    with pytest.raises(sz.SchemaError, match=pattern):
        load_trigger(bad)
    assert_user_error(cli("evaluate", "--model", str(bad), "--no-progress"), pattern)


def test_nan_normalization_statistics_are_refused_on_load(tmp_path, safe_trigger, cli):
    npz = io.BytesIO()
    np.savez(npz, mean=np.array([0.0, np.nan, 0, 0, 0, 0, 0, 0]), var=np.ones(8), epsilon=1e-8, clip=10.0)
    bad = rewrite_zip(safe_trigger, tmp_path / "nan.zip", replace={"normalization.npz": npz.getvalue()})
    with pytest.raises(sz.SchemaError, match="'mean' contains NaN"):
        load_trigger(bad)
    assert_user_error(cli("evaluate", "--model", str(bad)), "contains NaN")


def test_checkpoint_run_state_schema_errors(tmp_path, model, cli):
    run = tmp_path / "run"
    run.mkdir()
    good = sz.save_checkpoint_archive(
        tmp_path / "ck.zip", model, None, {"plant": "example1", "seed": "0", "hyperparams": {}}
    )
    rewrite_zip(good, run / "checkpoint.zip")
    with pytest.raises(TriggerFileError, match="'seed' has type str"):
        read_run_state(run / "checkpoint.zip")
    assert_user_error(cli("train", "--resume", "--out", str(run)), "'seed' has type str")
    tamper_json(good, run / "checkpoint.zip", "checkpoint.json", lambda o: [o])
    assert_user_error(cli("train", "--resume", "--out", str(run)), "must be a JSON object, got a list")


# ----------------------------------------------------------------------------- round trip and conversion


def test_round_trip_is_bit_exact(tmp_path, model, stats, safe_trigger):
    with zipfile.ZipFile(safe_trigger) as z:
        assert sorted(z.namelist()) == ["normalization.npz", "policy.npz", "trigger.json"]
    mean, var = stats
    original = LearnedTrigger(model, EXAMPLE1, mean, var, metadata={"update_cost": 0.01, "seed": 0, "train_dt": 0.01})
    loaded = load_trigger(safe_trigger)
    assert loaded.plant is EXAMPLE1 and loaded.metadata == original.metadata
    assert np.array_equal(loaded.obs_mean, mean) and np.array_equal(loaded.obs_var, var)
    obs = np.random.default_rng(2).normal(size=(500, 8)).astype(np.float32) * 3
    obs[:, 4] = np.abs(obs[:, 4])  # time since the last update
    np.testing.assert_array_equal(loaded.update_probability(obs), original.update_probability(obs))
    for decision in ("hazard", "argmax"):
        a = LearnedTrigger(model, EXAMPLE1, mean, var, metadata=original.metadata, decision=decision)
        b = load_trigger(safe_trigger, decision=decision)
        np.testing.assert_array_equal(a.predict(obs)[0], b.predict(obs)[0])
    # Saving the loaded trigger again gives the same file content.
    again = loaded.save(tmp_path / "again.zip")
    with zipfile.ZipFile(again) as z1, zipfile.ZipFile(safe_trigger) as z2:
        assert all(z1.read(n) == z2.read(n) for n in z2.namelist())


def test_convert_trigger_command(tmp_path, model, stats, cli):
    old = tmp_path / "old.zip"
    old.write_bytes(old_trigger_bytes(sb3_bytes(model), *stats))
    with pytest.raises(PickleRefusedError, match="convert-trigger"):
        load_trigger(old)
    assert_user_error(cli("evaluate", "--model", str(old)), "convert-trigger")
    new = tmp_path / "new.zip"
    assert_user_error(cli("convert-trigger", str(old), str(new)), "unpickles", "model.zip", "--trust")
    assert not new.exists()
    code, out, err = cli("convert-trigger", str(old), str(new), "--trust")
    assert code == 0, err
    assert "converted" in out and "warning: unpickling" in err and str(old) in err
    with zipfile.ZipFile(new) as z:
        assert sorted(z.namelist()) == ["normalization.npz", "policy.npz", "trigger.json"]
    converted = load_trigger(new)
    reference = LearnedTrigger(model, EXAMPLE1, *stats, metadata={"train_dt": 0.01})
    obs = np.random.default_rng(3).normal(size=(200, 8)).astype(np.float32)
    np.testing.assert_array_equal(converted.update_probability(obs), reference.update_probability(obs))
    assert converted.metadata["update_cost"] == 0.01 and converted.train_dt == 0.01
    # Errors: NEW exists, OLD is not an old-format file, OLD missing.
    assert_user_error(cli("convert-trigger", str(old), str(new), "--trust"), "exists", "--force")
    assert_user_error(cli("convert-trigger", str(new), str(tmp_path / "x.zip")), "already a pickle-free")
    assert_user_error(cli("convert-trigger", str(tmp_path / "nowhere.zip"), str(tmp_path / "y.zip")), "no such file")
    assert not (tmp_path / "x.zip").exists() and not (tmp_path / "y.zip").exists()
    assert convert_trigger(old, tmp_path / "lib.zip").exists()


def test_convert_a_plain_sb3_model_with_its_vecnormalize_as_an_rl_zoo_run_writes_them(tmp_path, model, cli):
    """RL Zoo saves ``best_model.zip`` (plain SB3) and ``vecnormalize.pkl``: one conversion, then safe everywhere."""
    from stable_baselines3.common.vec_env import DummyVecEnv, VecNormalize

    venv = VecNormalize(DummyVecEnv([lambda: EventTriggeredEnv(EXAMPLE1)]), norm_obs=True, clip_obs=10.0)
    venv.seed(0)
    venv.reset()
    for _ in range(50):  # moves the running statistics away from (0, 1)
        venv.step(np.array([1]))
    zoo_zip, zoo_pkl = tmp_path / "best_model.zip", tmp_path / "vecnormalize.pkl"
    model.save(zoo_zip)
    venv.save(zoo_pkl)
    new = tmp_path / "zoo_trigger.zip"
    assert_user_error(cli("convert-trigger", str(zoo_zip), str(new), "--trust"), "plain SB3 model", "--plant")
    assert_user_error(
        cli("convert-trigger", str(zoo_zip), str(new), "--plant", "example2", "--trust"),
        "cannot act on plant 'example2'",
    )
    assert_user_error(
        cli("convert-trigger", str(zoo_zip), str(new), "--plant", "example1", "--vecnormalize", str(zoo_pkl)),
        "--trust",
        str(zoo_pkl),
    )
    code, _, err = cli(  # trusted, so unpickled after the warning: the "statistics" are no VecNormalize
        "convert-trigger", str(zoo_zip), str(new), "--plant", "example1", "--vecnormalize", str(zoo_zip), "--trust"
    )
    warning, error = err.splitlines()
    assert code == 2 and warning.startswith("warning: unpickling") and "Traceback" not in err
    assert error.startswith("error: ") and "not a readable VecNormalize file" in error
    code, out, err = cli(
        "convert-trigger", str(zoo_zip), str(new), "--plant", "example1", "--vecnormalize", str(zoo_pkl), "--trust"
    )
    assert code == 0, err
    converted = load_trigger(new, decision="argmax")  # no allow_pickle: the new file is safe
    obs = np.random.default_rng(5).normal(size=(300, 8)).astype(np.float32) * 3
    expected, _ = model.predict(venv.normalize_obs(obs), deterministic=True)
    np.testing.assert_array_equal(converted.predict(obs)[0], expected)
    np.testing.assert_array_equal(converted.normalize(obs), venv.normalize_obs(obs))
    assert converted.plant is EXAMPLE1 or converted.plant.name == "example1"


# ----------------------------------------------------------------------------- output folders


def test_output_folder_errors_before_any_work(tmp_path, safe_trigger, cli):
    a_file = tmp_path / "a_file"
    a_file.write_text("x")
    assert_user_error(cli("evaluate", "--model", str(safe_trigger), "--out", str(a_file)), "existing file")
    assert_user_error(cli("evaluate", "--model", str(safe_trigger), "--out", str(a_file / "sub")), "is a file")
    assert_user_error(cli("evaluate", "--model", str(tmp_path)), "is a folder")
    assert_user_error(cli("train", "--out", str(a_file), "--timesteps", "64"), "existing file")
    assert_user_error(cli("train", "--out", str(a_file / "sub"), "--timesteps", "64"), "is a file")
    sweep = ("sweep", "--rules", "sigma_sf", "--sigma-factors", "1", "--update-cost-factors", "--no-progress")
    assert_user_error(cli(*sweep, "--out", str(a_file)), "existing file")
    assert a_file.read_text() == "x"


def test_unwritable_output_folder_is_refused_before_any_work(tmp_path, safe_trigger, cli, monkeypatch):
    import tempfile

    def refuse(*args, **kwargs):
        raise PermissionError(13, "Permission denied")

    monkeypatch.setattr(tempfile, "mkdtemp", refuse)
    monkeypatch.setattr(tempfile, "TemporaryFile", refuse)
    assert_user_error(cli("evaluate", "--model", str(safe_trigger), "--out", str(tmp_path / "new")), "not writable")
    assert_user_error(cli("train", "--out", str(tmp_path / "run"), "--timesteps", "64"), "not writable")
    assert not (tmp_path / "run").exists()
