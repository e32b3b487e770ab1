"""Data-parallel PPO (taichi_city.rl.distributed) with 2 gloo processes on the CPU: both ranks hold the same
weights after an update, and that update is the one a single process takes with the global batch; the
curriculum's success rate is the global one; `torchrun --nproc_per_node 2` trains and resumes.
"""

import json
import subprocess
import sys
from pathlib import Path

import pytest
import torch
import torch.distributed as dist
import torch.multiprocessing as mp

from taichi_city.rl import distributed
from taichi_city.rl.agent import Agent, Batch, UpdateConfig, make_optimizer, ppo_update
from taichi_city.rl.curriculum import StageSuccess

ROOT = Path(__file__).resolve().parents[1]
T, N, D, WORLD = 6, 8, 5, 2  # rollout steps, envs in all, observation floats, ranks
CFG = UpdateConfig(update_epochs=2, num_minibatches=3)


def global_batch() -> dict[str, torch.Tensor]:
    """A rollout laid out `(T, N, ...)` as the trainer's, with advantages whose mean and spread differ
    between the two halves of the env axis (so a per-rank normalisation would give another update)."""
    g = torch.Generator().manual_seed(7)
    adv = torch.randn(T, N, generator=g)
    adv[:, N // 2:] = adv[:, N // 2:] * 3 + 2
    return {"obs": torch.randn(T, N, D, generator=g), "actions": torch.randint(0, 8, (T, N), generator=g),
            "logp": -2 + 0.1 * torch.randn(T, N, generator=g), "values": torch.randn(T, N, generator=g),
            "advantages": adv, "returns": torch.randn(T, N, generator=g)}


def share(rank: int, world: int) -> Batch:
    """Rank `rank`'s slice of the env axis, flattened as the trainer flattens its own rollout."""
    envs = slice(rank * N // world, (rank + 1) * N // world)
    b = global_batch()
    return Batch(obs=b["obs"][:, envs].reshape(-1, D), actions=b["actions"][:, envs].reshape(-1),
                 **{k: b[k][:, envs].reshape(-1) for k in ("logp", "values", "advantages", "returns")})


def local_plan(rank: int) -> list[torch.Tensor]:
    """Rank `rank`'s minibatches (a shuffle of its own share per epoch, as `minibatch_plan` draws)."""
    g = torch.Generator().manual_seed(100 + rank)
    n = T * N // WORLD
    size = n // CFG.num_minibatches
    plan = []
    for _ in range(CFG.update_epochs):
        perm = torch.randperm(n, generator=g)
        plan += [perm[lo:lo + size] for lo in range(0, n, size)]
    return plan


def to_global(rank: int, idx: torch.Tensor) -> torch.Tensor:
    """Local flat index t * (N / WORLD) + e  ->  global t * N + rank * N / WORLD + e."""
    n = N // WORLD
    return (idx // n) * N + rank * n + idx % n


def worker(rank: int, store: str, out: str) -> None:
    dist.init_process_group("gloo", init_method=f"file://{store}", rank=rank, world_size=WORLD)
    torch.manual_seed(rank)  # different initial weights on each rank: the broadcast must even them out
    agent = Agent(D, 8, hidden=16, layers=2)
    distributed.broadcast_module(agent)
    optimizer = make_optimizer(agent, 1e-2)
    losses = ppo_update(agent, optimizer, share(rank, WORLD), local_plan(rank), CFG)
    success = StageSuccess(num_envs=N // WORLD, min_episodes=N, device="cpu")
    success.update(torch.ones(1, N // WORLD), torch.full((1, N // WORLD), float(rank == 0)))  # rank 0: all succeed
    torch.save({"agent": agent.state_dict(), "losses": losses, "rate": success.rate()}, Path(out) / f"rank{rank}.pt")
    dist.destroy_process_group()


@pytest.fixture(scope="module")
def ranks(tmp_path_factory) -> list[dict]:
    out = tmp_path_factory.mktemp("ranks")
    mp.start_processes(worker, args=(str(out / "store"), str(out)), nprocs=WORLD, start_method="spawn")
    return [torch.load(out / f"rank{r}.pt", weights_only=True) for r in range(WORLD)]


def test_ranks_hold_identical_weights_after_an_update(ranks):
    a, b = (r["agent"] for r in ranks)
    assert a.keys() == b.keys()
    for k in a:
        assert torch.equal(a[k], b[k]), k


def test_two_ranks_with_half_each_take_the_update_of_one_with_the_global_batch(ranks):
    torch.manual_seed(0)  # rank 0's initial weights, which the broadcast gave both ranks
    agent = Agent(D, 8, hidden=16, layers=2)
    start = {k: v.clone() for k, v in agent.state_dict().items()}
    b = global_batch()
    whole = Batch(obs=b["obs"].reshape(-1, D), actions=b["actions"].reshape(-1),
                  **{k: b[k].reshape(-1) for k in ("logp", "values", "advantages", "returns")})
    plans = [local_plan(r) for r in range(WORLD)]
    plan = [torch.cat([to_global(r, plans[r][k]) for r in range(WORLD)]) for k in range(len(plans[0]))]
    losses = ppo_update(agent, make_optimizer(agent, 1e-2), whole, plan, CFG)
    moved = max((agent.state_dict()[k] - start[k]).abs().max().item() for k in start)
    assert moved > 1e-3, "the update must move the weights for the comparison to mean anything"
    for k, v in agent.state_dict().items():
        torch.testing.assert_close(ranks[0]["agent"][k], v, rtol=1e-4, atol=1e-5, msg=k)
    for name, v in losses.items():  # the logged losses are the ranks' mean (of the last minibatch)
        assert ranks[0]["losses"][name] == pytest.approx(v, rel=1e-3, abs=1e-5), name


def test_the_success_rate_is_global(ranks):
    for r in ranks:  # rank 0's envs all succeeded, rank 1's none: 50% on both, 8 episodes in all
        assert r["rate"] == (0.5, True)


def test_minibatch_shares_add_up_to_the_global_minibatch():
    """Each global minibatch is the union of the ranks' parts, and each epoch covers every sample once."""
    plans = [local_plan(r) for r in range(WORLD)]
    for epoch in range(CFG.update_epochs):
        seen = torch.cat([to_global(r, plans[r][epoch * CFG.num_minibatches + k])
                          for r in range(WORLD) for k in range(CFG.num_minibatches)])
        assert sorted(seen.tolist()) == list(range(T * N))


TINY_CITY = {"name": "tiny", "size": [12, 12, 6], "cell": [1, 2], "start": [0.5, 0.5, 0.5],
             "buildings": [{"min": [4, 4, 0], "max": [8, 8, 4]}]}


def torchrun(*args: str) -> subprocess.CompletedProcess:
    cmd = [sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc_per_node", str(WORLD),
           str(ROOT / "agents" / "ppo_taichi.py"), *args]
    return subprocess.run(cmd, capture_output=True, text=True, timeout=600, cwd=ROOT)


@pytest.mark.slow  # tens of seconds on 2 cores: left out of the default run
def test_torchrun_trains_and_resumes(tmp_path):
    city = tmp_path / "tiny.json"
    city.write_text(json.dumps(TINY_CITY))
    runs = tmp_path / "runs"
    small = ["--city", str(city), "--num-envs", "8", "--num-steps", "16", "--num-minibatches", "2", "--hidden", "32",
             "--no-progress", "--seed", "0", "--runs-dir", str(runs), "--threads", "1"]
    r = torchrun(*small, "--total-timesteps", str(2 * 8 * 16))
    assert r.returncode == 0, r.stdout + r.stderr
    assert r.stdout.count("done: step 256") == 1  # rank 0 reports, once
    (run_dir,) = runs.iterdir()
    assert len(list(run_dir.glob("events.out.tfevents.*"))) == 1  # rank 0 logs
    ckpt = torch.load(run_dir / "checkpoint.pt", weights_only=True)
    assert ckpt["global_step"] == 256 and ckpt["args"]["world_size"] == WORLD and ckpt["args"]["local_num_envs"] == 4
    r = torchrun(*small, "--total-timesteps", str(4 * 8 * 16), "--resume", str(run_dir / "checkpoint.pt"))
    assert r.returncode == 0, r.stdout + r.stderr
    assert r.stdout.count("resumed") == 1
    ckpt = torch.load(run_dir / "checkpoint.pt", weights_only=True)
    assert ckpt["global_step"] == 512 and ckpt["iteration"] == 4

