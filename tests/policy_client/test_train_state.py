"""Resumable training: a run killed at any moment resumes bit for bit; bad states are refused in one line;
devices; two torchrun (gloo) processes equal one process."""

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

torch = pytest.importorskip("torch")

from policy_synth import make_episodes  # noqa: E402

from skillmemo.policy_client.cli import main  # noqa: E402
from skillmemo.policy_client.config import TrainConfig  # noqa: E402
from skillmemo.policy_client.train_state import TrainStateError, read_state, write_state  # noqa: E402
from skillmemo.policy_client.trainer import EMA  # noqa: E402
from skillmemo.protocol.episodes import write_episodes  # noqa: E402

HERE = Path(__file__).parent
TINY = ["--latent-dim", "16", "--encoder-hidden", "16", "--channels", "8", "--expert-hidden", "8",
        "--router-hidden", "8", "--task-embed-dim", "2", "--diffusion-steps", "10", "--ddim-steps", "2",
        "--horizon", "8", "--action-steps", "4", "--n-experts", "3", "--batch-size", "8", "--no-progress",
        "--num-threads", "1", "--device", "cpu"]
GUARD_S = 300  # only bounds a hang; never a timing claim


@pytest.fixture
def demos(tmp_path):
    p = tmp_path / "demos.mcap"
    write_episodes(p, make_episodes(3))
    return p


def train_cmd(demos, out, *extra):
    return [sys.executable, "-m", "skillmemo.policy_client", "train", "--demos", str(demos), "--out", str(out), *TINY, *extra]


def run(cmd, env=None):
    env = {**os.environ, "OMP_NUM_THREADS": "1", **(env or {})}
    return subprocess.run(cmd, capture_output=True, text=True, timeout=GUARD_S, env=env)


def weights(state_path):
    blob = read_state(state_path)
    return blob["model"], blob["ema"], blob["step"]


def error_line(err: str) -> str:
    """The one error line of a refusal (an info line such as 'device cpu, resuming from' may precede it)."""
    lines = [ln for ln in err.strip().splitlines() if "error:" in ln]
    assert len(lines) == 1, err
    return lines[0]


def assert_equal_bits(a, b):
    assert a.keys() == b.keys()
    for k in a:
        assert torch.equal(a[k], b[k]), k


def test_sigkill_at_any_moment_then_the_same_command_resumes_bit_for_bit(demos, tmp_path):
    ref = run(train_cmd(demos, tmp_path / "ref.pt", "--steps", "60"))
    assert ref.returncode == 0, ref.stderr
    cmd = train_cmd(demos, tmp_path / "cut.pt", "--steps", "60", "--checkpoint-every", "7")
    state = tmp_path / "cut.state.pt"
    p = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, env={**os.environ, "OMP_NUM_THREADS": "1"})
    t0 = time.monotonic()
    while not state.exists() and p.poll() is None and time.monotonic() - t0 < GUARD_S:
        time.sleep(0.005)
    p.send_signal(signal.SIGKILL)  # wherever it is: between states, or inside a write
    p.wait(timeout=GUARD_S)
    first = read_state(state)["step"] if state.exists() else 0
    again = run(cmd)
    assert again.returncode == 0, again.stderr
    out = json.loads(again.stdout)
    assert out["step"] == 60 and out["resumed_from"] == first
    m_ref, e_ref, _ = weights(tmp_path / "ref.state.pt")
    m_cut, e_cut, _ = weights(state)
    assert_equal_bits(m_ref, m_cut)
    assert_equal_bits(e_ref, e_cut)
    # the policy checkpoints (the EMA weights) agree too
    assert_equal_bits(torch.load(tmp_path / "ref.pt", weights_only=True)["state_dict"],
                      torch.load(tmp_path / "cut.pt", weights_only=True)["state_dict"])


@pytest.mark.parametrize("die_in", [1, 2])
def test_a_kill_inside_the_state_write_leaves_the_previous_state_and_the_rerun_matches(demos, tmp_path, die_in):
    ref = run(train_cmd(demos, tmp_path / "ref.pt", "--steps", "30"))
    assert ref.returncode == 0, ref.stderr
    cmd = train_cmd(demos, tmp_path / "cut.pt", "--steps", "30", "--checkpoint-every", "10")
    dying = run([sys.executable, str(HERE / "train_dies_in_write.py"), *cmd[3:]],
                env={"DIE_IN_WRITE": str(die_in)})
    assert dying.returncode == -signal.SIGKILL
    state = tmp_path / "cut.state.pt"
    strays = list(tmp_path.glob("cut.state.pt.tmp-*"))
    assert len(strays) == 1  # the half-written temp file, never renamed over the state
    if die_in == 1:
        assert not state.exists()
    else:
        assert read_state(state)["step"] == 10  # the last whole state
    again = run(cmd)
    assert again.returncode == 0, again.stderr
    assert json.loads(again.stdout)["resumed_from"] == (0 if die_in == 1 else 10)
    assert not list(tmp_path.glob("cut.state.pt.tmp-*"))  # the next write removed the stray
    assert_equal_bits(weights(tmp_path / "ref.state.pt")[0], weights(state)[0])


def test_a_truncated_or_garbage_state_is_refused_in_one_line_and_left_alone(demos, tmp_path, capsys):
    out = tmp_path / "p.pt"
    assert main(["train", "--demos", str(demos), "--out", str(out), *TINY, "--steps", "6"]) == 0
    state = tmp_path / "p.state.pt"
    whole = state.read_bytes()
    for bad in (whole[: len(whole) // 2], b"", b"not a torch file at all"):
        state.write_bytes(bad)
        capsys.readouterr()
        assert main(["train", "--demos", str(demos), "--out", str(out), *TINY, "--steps", "12"]) == 2
        err = capsys.readouterr().err.strip()
        assert len(err.splitlines()) == 1 and "truncated or corrupt training state" in err and "--restart" in err  # nothing before it
        assert state.read_bytes() == bad  # nothing written over it: never a silent restart from step 0
    state.write_bytes(whole)
    assert main(["train", "--demos", str(demos), "--out", str(out), *TINY, "--steps", "6", "--restart"]) == 0


def test_another_config_names_the_fields_and_another_file_kind_or_family_is_refused(demos, tmp_path, capsys):
    out = tmp_path / "p.pt"
    assert main(["train", "--demos", str(demos), "--out", str(out), *TINY, "--steps", "6"]) == 0
    capsys.readouterr()
    assert main(["train", "--demos", str(demos), "--out", str(out), *TINY, "--steps", "6", "--lr", "0.0001",
                 "--channels", "16"]) == 2
    err = error_line(capsys.readouterr().err)
    assert "TrainConfig.lr 0.001 -> 0.0001" in err and "ModelConfig.channels 8 -> 16" in err
    # how a run computes may change: device, threads, checkpoint cadence
    assert main(["train", "--demos", str(demos), "--out", str(out), *TINY, "--steps", "6", "--checkpoint-every", "2",
                 "--num-threads", "2"]) == 0
    capsys.readouterr()
    # other demonstrations
    other = tmp_path / "other.mcap"
    write_episodes(other, make_episodes(2))
    assert main(["train", "--demos", str(other), "--out", str(out), *TINY, "--steps", "6"]) == 2
    assert "demonstrations" in capsys.readouterr().err
    # a policy checkpoint given as the state
    assert main(["train", "--demos", str(demos), "--out", str(tmp_path / "q.pt"), "--state", str(out), *TINY, "--steps", "6"]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "a policy checkpoint" in err
    # another model family
    blob = torch.load(tmp_path / "p.state.pt", weights_only=True)
    fam = tmp_path / "fam.state.pt"
    torch.save({**blob, "family": "transformer-bc"}, fam)
    assert main(["train", "--demos", str(demos), "--out", str(tmp_path / "r.pt"), "--state", str(fam), *TINY, "--steps", "6"]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "model family 'transformer-bc'" in err


def test_a_constant_lr_run_extends_and_a_cosine_one_is_refused_a_new_length(demos, tmp_path, capsys):
    base = ["train", "--demos", str(demos), *TINY]
    assert main([*base, "--out", str(tmp_path / "ref.pt"), "--steps", "20", "--lr-schedule", "constant"]) == 0
    assert main([*base, "--out", str(tmp_path / "ext.pt"), "--steps", "12", "--lr-schedule", "constant"]) == 0
    assert main([*base, "--out", str(tmp_path / "ext.pt"), "--steps", "20", "--lr-schedule", "constant"]) == 0
    assert_equal_bits(weights(tmp_path / "ref.state.pt")[0], weights(tmp_path / "ext.state.pt")[0])
    assert main([*base, "--out", str(tmp_path / "cos.pt"), "--steps", "12"]) == 0
    capsys.readouterr()
    assert main([*base, "--out", str(tmp_path / "cos.pt"), "--steps", "20"]) == 2
    assert "TrainConfig.steps 12 -> 20" in capsys.readouterr().err


def test_write_state_is_atomic_and_read_state_refuses_a_foreign_format(tmp_path):
    p = tmp_path / "s.pt"
    write_state(p, {"step": 3})
    torch.save({"format": "something.else"}, tmp_path / "x.pt")
    with pytest.raises(TrainStateError, match="not a skillmemo.train-state file"):
        read_state(tmp_path / "x.pt")
    with pytest.raises(TrainStateError, match="truncated or corrupt"):
        read_state(p)  # a state without its parts
    assert not list(tmp_path.glob("*.tmp-*"))


def test_ema_warmups():
    lin = torch.nn.Linear(2, 2)
    old, dp = EMA(lin, 0.995), EMA(lin, 0.9999, power=0.75)
    assert old.decay(0) == pytest.approx(1 / 10) and old.decay(10_000) == 0.995
    # Diffusion Policy's EMAModel: 1 - (1 + s)^-0.75, capped
    assert dp.decay(0) == 0.0
    assert dp.decay(999) == pytest.approx(1 - 1000 ** -0.75)
    assert dp.decay(10 ** 9) == 0.9999


@pytest.mark.skipif(torch.cuda.is_available(), reason="this machine has a GPU")
def test_cuda_on_a_machine_without_a_gpu_is_one_line_and_auto_says_cpu(demos, tmp_path, capsys):
    args = ["train", "--demos", str(demos), "--out", str(tmp_path / "p.pt"), *TINY, "--steps", "2"]
    for dev in ("cuda", "cuda:1"):
        assert main([*args, "--device", dev]) == 2
        err = capsys.readouterr().err.strip()
        assert len(err.splitlines()) == 1 and "no CUDA GPU" in err
    assert not (tmp_path / "p.pt").exists()
    assert main([*args, "--device", "auto"]) == 0
    assert "device cpu (auto)" in capsys.readouterr().err
    assert main([*args, "--device", "cpu", "--precision", "bf16", "--restart"]) == 2
    assert "bf16" in capsys.readouterr().err
    with pytest.raises(ValueError, match="TrainConfig.device='tpu'"):
        TrainConfig(device="tpu")


@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs a CUDA GPU")
@pytest.mark.parametrize("precision", ["fp32", "bf16"])
def test_cuda_training_resumes_and_its_state_loads_on_the_cpu(demos, tmp_path, capsys, precision):
    args = ["train", "--demos", str(demos), "--out", str(tmp_path / "p.pt"), *TINY[:-2], "--device", "cuda",
            "--precision", precision]
    assert main([*args, "--steps", "10", "--lr-schedule", "constant"]) == 0
    assert main([*args, "--steps", "20", "--lr-schedule", "constant"]) == 0
    out = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert out["device"].startswith("cuda") and out["resumed_from"] == 10 and out["step"] == 20
    model, _, step = weights(tmp_path / "p.state.pt")
    assert step == 20 and all(v.device.type == "cpu" for v in model.values())


@pytest.mark.slow
def test_two_gloo_processes_with_global_batch_b_equal_one_process_with_batch_b(demos, tmp_path):
    """torchrun, 2 CPU processes (gloo), global batch 8 (4 per rank) against 1 process at batch 8, 20
    steps, with heavy gate losses so that per-shard load balancing or PID would show; and a run
    of 2 processes resumed by 1 (the world size is how, not what: the same global batches).

    Tolerance: the runs differ only in float32 summation order (the gradient all-reduce and the
    mean MSE over two shards), about 1e-7 relative per step; measured here 6e-8 after 20 steps.
    The bound 1e-4 is far above that and far below what a wrong shard, a missing gather or an
    unaveraged gradient moves a weight in one step (about the lr, 1e-3): the control below, the
    same run with another seed, differs by more than 1e-3.

    ``--channels 16``: at 8 channels each GroupNorm group holds one channel, so the conv bias before
    it has a true gradient of exactly zero; Adam turns the float noise left in it into steps of
    +-lr whose signs differ between summation orders (measured: 1e-3 apart with no gate loss at all).
    """
    common = ["--lb-weight", "1", "--pid-weight", "1", "--z-weight", "0.1", "--lr-schedule", "constant", "--channels", "16"]
    torchrun = [sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc-per-node", "2",
                "-m", "skillmemo.policy_client", "train", "--demos", str(demos), *TINY, *common]
    one = run(train_cmd(demos, tmp_path / "one.pt", *common, "--steps", "20"))
    assert one.returncode == 0, one.stderr
    two = run([*torchrun, "--out", str(tmp_path / "two.pt"), "--steps", "20"])
    assert two.returncode == 0, two.stderr
    assert json.loads(two.stdout.strip().splitlines()[-1])["world_size"] == 2
    half = run([*torchrun, "--out", str(tmp_path / "mix.pt"), "--steps", "10"])
    assert half.returncode == 0, half.stderr
    assert read_state(tmp_path / "mix.state.pt")["world_size"] == 2
    rest = run(train_cmd(demos, tmp_path / "mix.pt", *common, "--steps", "20"))
    assert rest.returncode == 0, rest.stderr
    assert json.loads(rest.stdout)["resumed_from"] == 10
    ctl = run(train_cmd(demos, tmp_path / "ctl.pt", *common, "--steps", "20", "--seed", "1"))
    assert ctl.returncode == 0, ctl.stderr
    a, b, m, c = (weights(tmp_path / f"{n}.state.pt")[0] for n in ("one", "two", "mix", "ctl"))

    def worst(x, y):
        return max((x[k] - y[k]).abs().max().item() for k in x if x[k].is_floating_point())

    assert worst(a, b) < 1e-4
    assert worst(a, m) < 1e-4
    assert worst(a, c) > 1e-3
