"""Data-parallel training (torchrun, gloo on this CPU; NCCL under the ``gpu`` marker).

The default suite checks the pieces in one process: the torchrun environment, the sampler's partition of
the global batch, the batch-size check, BatchNorm conversion. The ``slow`` tests start real torchrun jobs of
``python -m viola_rl train`` on a tiny synthetic dataset (20 steps of the ``quick`` preset):

* 2 ranks at per-rank batch 2 follow 1 rank at batch 4 over 20 steps: every step's training loss and every
  selection loss within ``LOSS_TOL`` = 1e-4 (absolute + relative: NLLs cross zero), and the final weights within ``PARAM_RTOL`` = 1e-2
  of the distance they moved from their initial values (L2 over all weights). The two runs compute the same
  sums in another order (gloo adds the ranks' gradient halves and BatchNorm's statistics; one process
  reduces over the whole batch at once), which changes float32 results in the last bits. Measured on this
  machine: losses within 7e-6 absolute (2e-6 relative), weights 5.5e-4 of their travel. Weights are compared
  by travel rather than one by one because AdamW moves a weight whose gradient is near zero by about +-lr
  whatever the gradient's size, so rounding can flip single steps. For scale: with BatchNorm left per rank
  (statistics of half the batch) the selection loss at step 10 differed by 25 % (-3.41 vs -2.70).
  Random augmentation, dropout and box noise are off there: they draw from each rank's own RNG, so they
  match one process only in distribution.
* a 2-rank job killed with SIGKILL and resumed with 2 ranks ends with exactly the weights of the job that
  was never stopped (augmentation and dropout on: each rank's RNG state is restored);
* the same checkpoint resumed by a 1-rank job finishes, on the same global batches.
"""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
import torch

from viola_rl.data.sampler import SequenceDataset
from viola_rl.data.synthetic import write_synthetic
from viola_rl.distributed import DistributedBatchNorm2d, convert_batchnorm, env_context, per_rank_batch

from ..agents.test_viola import make_dataset

PARAM_RTOL = 1e-2
LOSS_TOL = 1e-4
STEPS = 20
#: no random regulariser: the comparison with one process is sample for sample
DETERMINISTIC = ["crop_pad=0", "random_erasing=false", "dropout=0", "drop_path=0", "box_noise=0"]


# ------------------------------------------------------------------------------------ one process
def test_env_context(monkeypatch):
    for name in ("RANK", "WORLD_SIZE", "LOCAL_RANK"):
        monkeypatch.delenv(name, raising=False)
    assert env_context() is None
    monkeypatch.setenv("RANK", "1")
    monkeypatch.setenv("WORLD_SIZE", "2")
    monkeypatch.setenv("LOCAL_RANK", "1")
    ctx = env_context()
    assert (ctx.rank, ctx.world_size, ctx.local_rank, ctx.is_main) == (1, 2, 1, False)
    monkeypatch.setenv("RANK", "2")
    with pytest.raises(ValueError, match="outside WORLD_SIZE=2"):
        env_context()


def test_per_rank_batch_refuses_an_uneven_split():
    assert per_rank_batch(16, 4) == 4
    with pytest.raises(ValueError, match="batch_size=15 does not split over 2 ranks"):
        per_rank_batch(15, 2)


def test_shards_are_disjoint_parts_of_the_global_batch(tmp_path):
    data = write_synthetic(tmp_path / "s.hdf5", [3, 12, 25, 7], image_size=8)
    whole = SequenceDataset(data, ["robot0_joint_pos"], batch_size=6, seq_len=5, seed=3)
    shards = [
        SequenceDataset(data, ["robot0_joint_pos"], batch_size=2, seq_len=5, seed=3, shard=(r, 3))
        for r in range(3)
    ]
    for _ in range(4):
        batch = whole.sample()
        parts = [s.sample() for s in shards]
        for key in ("robot0_joint_pos", "mask", "action"):
            assert torch.equal(torch.cat([p[key] for p in parts]), batch[key]), key
    with pytest.raises(ValueError, match="needs a seed"):
        SequenceDataset(data, batch_size=2, shard=(0, 2))
    with pytest.raises(ValueError, match="0 <= rank < world_size"):
        SequenceDataset(data, batch_size=2, seed=0, shard=(2, 2))


def test_training_windows_refuse_an_uneven_batch(tmp_path, monkeypatch):
    from viola_rl.agents.imitation import ImitationAgent

    data = make_dataset(tmp_path / "syn.hdf5")
    for name, value in (("RANK", "0"), ("WORLD_SIZE", "3"), ("LOCAL_RANK", "0")):
        monkeypatch.setenv(name, value)
    agent = ImitationAgent(None, data, "quick", logger=None, log_dir=tmp_path)  # quick: batch 4
    with pytest.raises(ValueError, match="batch_size=4 does not split over 3 ranks"):
        agent._training_data()


def test_converted_batchnorm_is_batchnorm_alone():
    torch.manual_seed(0)
    net = torch.nn.Sequential(torch.nn.Conv2d(3, 4, 3), torch.nn.BatchNorm2d(4), torch.nn.ReLU())
    ref = torch.nn.Sequential(torch.nn.Conv2d(3, 4, 3), torch.nn.BatchNorm2d(4), torch.nn.ReLU())
    ref.load_state_dict(net.state_dict())
    params = [id(p) for p in net.parameters()]
    assert convert_batchnorm(net) == 1
    assert isinstance(net[1], DistributedBatchNorm2d) and isinstance(net[1], torch.nn.BatchNorm2d)
    assert [id(p) for p in net.parameters()] == params and net.state_dict().keys() == ref.state_dict().keys()
    x = torch.randn(5, 3, 8, 8)
    assert torch.equal(net(x), ref(x))  # no process group: plain BatchNorm
    assert torch.equal(net[1].running_mean, ref[1].running_mean)


def test_rng_restore_for_another_number_of_ranks():
    from viola_rl.agents.rng import get_rng_state, restore_rng_state
    from viola_rl.distributed import rank_seed

    gen = torch.Generator().manual_seed(1)
    torch.rand(3, generator=gen)
    ranks = []
    for r in range(2):  # what two ranks would have gathered
        torch.manual_seed(100 + r)
        ranks.append(get_rng_state())
    state = {"rng": get_rng_state([gen]), "rank_rng": ranks}
    expected_shared = torch.rand(4, generator=gen)
    # same number of ranks: the shared generator and this rank's own stream continue exactly
    torch.manual_seed(100 + 1)
    own = torch.rand(2)
    other = torch.Generator()
    restore_rng_state(state, [other], rank=1, world_size=2, seed=7, step=10)
    assert torch.equal(torch.rand(4, generator=other), expected_shared) and torch.equal(torch.rand(2), own)
    # three ranks now: the shared stream still continues; rank 2's own stream starts from rank_seed
    restore_rng_state(state, [other], rank=2, world_size=3, seed=7, step=10)
    assert torch.equal(torch.rand(4, generator=other), expected_shared)
    torch.manual_seed(rank_seed(7, 2, 10))
    fresh = torch.rand(2)
    restore_rng_state(state, [other], rank=2, world_size=3, seed=7, step=10)
    assert torch.equal(torch.rand(2), fresh)
    # a plain process's checkpoint (no private generators) in a torchrun job: a stream fixed by seed and step
    plain = {"rng": get_rng_state()}
    a, b = torch.Generator(), torch.Generator()
    restore_rng_state(plain, [a], rank=0, world_size=2, seed=7, step=10)
    restore_rng_state(plain, [b], rank=1, world_size=2, seed=7, step=10)
    assert torch.equal(torch.rand(3, generator=a), torch.rand(3, generator=b))


# ------------------------------------------------------------------------ torchrun jobs (slow)
def _train_cmd(nproc: int, data: Path, log_dir: Path, name: str, *extra: str) -> list[str]:
    return [
        sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc_per_node", str(nproc),
        "-m", "viola_rl", "train", "--dataset", str(data), "--preset", "quick", "--total-steps", str(STEPS),
        "--log-dir", str(log_dir), "--exp-name", name, "--logger", "none", "--no-progress",
        "--set", "checkpoint_every=5", "lr=3e-3", *extra,
    ]  # fmt: skip


def _env() -> dict[str, str]:
    return {**os.environ, "OMP_NUM_THREADS": "1", "MUJOCO_GL": os.environ.get("MUJOCO_GL", "egl")}


def _run(cmd: list[str]) -> None:
    out = subprocess.run(cmd, env=_env(), capture_output=True, text=True, timeout=600)
    assert out.returncode == 0, out.stderr[-3000:]


def _last(log_dir: Path, name: str) -> dict:
    return torch.load(log_dir / name / "checkpoints" / "last.pt", weights_only=True)


def _run_and_kill(cmd: list[str], last: Path, after_step: int) -> int:
    """Start ``cmd``; SIGKILL its whole process group once ``last`` holds a step >= ``after_step``."""
    proc = subprocess.Popen(cmd, env=_env(), start_new_session=True,
                            stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)  # fmt: skip
    deadline = time.monotonic() + 600
    try:
        while time.monotonic() < deadline:
            if proc.poll() is not None:
                pytest.fail(f"the job ended before it was killed: {proc.stderr.read()[-2000:]}")
            if last.exists():
                step = int(torch.load(last, weights_only=True)["step"])
                if step >= after_step:
                    os.killpg(proc.pid, signal.SIGKILL)
                    proc.wait()
                    return step
            time.sleep(0.05)
        pytest.fail("no checkpoint in time")
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.wait()
    return -1


@pytest.fixture(scope="module")
def dataset(tmp_path_factory) -> Path:
    return make_dataset(tmp_path_factory.mktemp("ddp") / "syn.hdf5")


@pytest.mark.slow
def test_two_ranks_follow_one_rank_at_the_same_global_batch(dataset, tmp_path):
    deterministic = ["--set", *DETERMINISTIC]
    _run(_train_cmd(1, dataset, tmp_path, "one", *deterministic))
    _run(_train_cmd(2, dataset, tmp_path, "two", *deterministic, "--logger", "csv"))
    one, two = _last(tmp_path, "one"), _last(tmp_path, "two")
    assert one["step"] == two["step"] == STEPS and two["world_size"] == 2 and len(two["rank_rng"]) == 2
    losses = torch.tensor([one["curve"]["loss"], two["curve"]["loss"]])
    torch.testing.assert_close(losses[1], losses[0], rtol=LOSS_TOL, atol=LOSS_TOL)
    assert losses[0, -5:].mean() < losses[0, :5].mean()  # it learned something: the comparison means a run
    torch.testing.assert_close(
        torch.tensor(two["curve"]["ckpt_loss"]),
        torch.tensor(one["curve"]["ckpt_loss"]),
        rtol=LOSS_TOL,
        atol=LOSS_TOL,
    )
    initial = _initial(dataset, tmp_path)
    gap = sum(float(((two["policy"][k] - one["policy"][k]) ** 2).sum()) for k in initial) ** 0.5
    travel = sum(float(((one["policy"][k] - v) ** 2).sum()) for k, v in initial.items()) ** 0.5
    assert gap < PARAM_RTOL * travel, (gap, travel)
    assert (tmp_path / "two" / "model.pt").is_file()
    # rank 0 alone logs: one row per step (the quick preset logs every step), not one per rank
    rows = (tmp_path / "two" / "scalars" / "train" / "loss.csv").read_text().split()
    assert [int(r.split(",")[0]) for r in rows] == list(range(1, STEPS + 1))


def _initial(dataset: Path, tmp_path: Path) -> dict[str, torch.Tensor]:
    from viola_rl.agents.imitation import ImitationAgent

    agent = ImitationAgent(None, dataset, "quick", logger=None, log_dir=tmp_path)
    state = agent.policy.state_dict()  # the weights (not BatchNorm's running statistics)
    return {k: v for k, v in state.items() if v.is_floating_point() and "running_" not in k}


@pytest.mark.slow
def test_killed_job_resumes_exactly_with_the_same_ranks_and_with_one(dataset, tmp_path):
    _run(_train_cmd(2, dataset, tmp_path, "full"))  # augmentation, dropout, box noise on
    killed_at = _run_and_kill(
        _train_cmd(2, dataset, tmp_path, "cut"), tmp_path / "cut" / "checkpoints" / "last.pt", after_step=5
    )
    assert 5 <= killed_at < STEPS
    subprocess.run(["cp", "-r", str(tmp_path / "cut"), str(tmp_path / "cut1")], check=True)
    _run(_train_cmd(2, dataset, tmp_path, "cut", "--resume"))
    full, resumed = _last(tmp_path, "full"), _last(tmp_path, "cut")
    assert resumed["step"] == STEPS and resumed["curve"]["loss"] == full["curve"]["loss"]
    for key, value in full["policy"].items():
        assert torch.equal(resumed["policy"][key], value), key
    # another number of ranks: the same global batches go on, each rank's augmentation restarts
    _run(_train_cmd(1, dataset, tmp_path, "cut1", "--resume"))
    one = _last(tmp_path, "cut1")
    assert one["step"] == STEPS and one["world_size"] == 1
    n = len(one["curve"]["loss"])
    assert n == STEPS and one["curve"]["loss"][:killed_at] == full["curve"]["loss"][:killed_at]
    assert all(torch.isfinite(torch.tensor(one["curve"]["loss"])))


# ------------------------------------------------------------------------------------------ CUDA
@pytest.mark.gpu
def test_sampler_pins_and_copies_to_cuda(tmp_path):
    if not torch.cuda.is_available():
        pytest.fail("the gpu marker needs a CUDA device")
    data = write_synthetic(tmp_path / "s.hdf5", [12, 9], image_size=8)
    ds = SequenceDataset(data, batch_size=4, seq_len=5, seed=0, device="cuda")
    batch = ds.sample()
    assert batch.device.type == "cuda" and batch["agentview_image"].is_cuda and batch["mask"].is_cuda
    cpu = SequenceDataset(data, batch_size=4, seq_len=5, seed=0).sample()
    assert torch.equal(batch["robot0_joint_pos"].cpu(), cpu["robot0_joint_pos"])


@pytest.mark.gpu
def test_one_rank_nccl_job_trains_on_cuda(dataset, tmp_path):
    if not torch.cuda.is_available():
        pytest.fail("the gpu marker needs a CUDA device")
    _run(_train_cmd(1, dataset, tmp_path, "cuda", "--device", "cuda"))
    last = _last(tmp_path, "cuda")
    assert last["step"] == STEPS and last["world_size"] == 1
    assert all(torch.isfinite(torch.tensor(last["curve"]["loss"])))


@pytest.mark.gpu
def test_two_gpu_ranks_follow_one(dataset, tmp_path):
    """NCCL, BatchNorm statistics reduced over both GPUs; fp32 (no bf16 autocast). The tolerance is wider
    than on the CPU: cuDNN's convolutions run in TF32 by default and pick their algorithms per shape."""
    if torch.cuda.device_count() < 2:
        pytest.skip("needs 2 GPUs")
    common = ["--device", "cuda", "--set", *DETERMINISTIC, "precision=fp32"]
    _run(_train_cmd(1, dataset, tmp_path, "g1", *common))
    _run(_train_cmd(2, dataset, tmp_path, "g2", *common))
    one, two = _last(tmp_path, "g1"), _last(tmp_path, "g2")
    for key, value in one["policy"].items():
        if value.is_floating_point():
            torch.testing.assert_close(two["policy"][key], value, atol=1e-3, rtol=0, msg=key)


@pytest.mark.gpu
def test_cpu_and_gpu_forward_passes_agree(tmp_path, load_script):
    """The paper-size actor's GMM and NLL on the CPU (fp32) vs CUDA, fp32 and bf16 (benchmarks/gpu_check.py)."""
    if not torch.cuda.is_available():
        pytest.fail("the gpu marker needs a CUDA device")
    check = load_script("benchmarks/gpu_check.py")
    result = check.forward_equality(tmp_path / "forward.json")
    assert result["bf16_trunks"] == 2
    assert result["pass"]["cuda_fp32"], result["error"]
    assert result["pass"]["cuda_bf16"], result["error"]
