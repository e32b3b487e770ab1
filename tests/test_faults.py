"""Faults during training: the disk holding the run folder fills up.

The fault is real: the run folder is a small tmpfs in a private mount namespace (`unshare -rm`, no
root needed where user namespaces are allowed), shrunk to just above what is used once the first
checkpoint is written, so every later checkpoint write fails with ENOSPC (a new checkpoint needs room
for its temporary file beside the old one). Training must keep going to its end, say so once per
failed write (path and reason), keep the last good checkpoint intact, and that checkpoint must resume.
Where no tmpfs can be mounted, the slow variant makes writes fail with EFBIG through RLIMIT_FSIZE.
"""

from __future__ import annotations

import resource
import shutil
import signal
import subprocess
import sys
from pathlib import Path

import pytest
import torch

ROOT = Path(__file__).resolve().parents[1]
SCRIPT = ROOT / "agents" / "ppo_taichi.py"
CITY = str(ROOT / "cities" / "curriculum" / "01_1_building.json")
N, T, K, EVERY = 8, 4, 20, 2  # envs, steps, iterations, checkpoint every
TINY = ["--city", CITY, "--num-envs", str(N), "--num-steps", str(T), "--num-minibatches", "2", "--hidden", "32",
        "--no-progress", "--seed", "0", "--threads", "1", "--checkpoint-every", str(EVERY), "--total-timesteps", str(K * N * T)]

FILL_UP = r"""
set -u
mount -t tmpfs -o size=64m none "$RUNS" || exit 90
"$PYTHON" "$SCRIPT" "$@" --runs-dir "$RUNS" > "$OUT/stdout" 2> "$OUT/stderr" &
pid=$!
while ! ls "$RUNS"/*/checkpoint.pt > /dev/null 2>&1; do
    kill -0 $pid 2> /dev/null || break
    sleep 0.01
done
ckpt_kb=$(( $(stat -c %s "$RUNS"/*/checkpoint.pt) / 1024 ))
used_kb=$(df -k --output=used "$RUNS" | tail -1)
mount -o remount,size=$(( used_kb + ckpt_kb / 2 ))k "$RUNS" || exit 91
wait $pid
echo $? > "$OUT/rc"
cp -a "$RUNS"/. "$OUT/runs/"
"""


def tmpfs_possible() -> bool:
    if not shutil.which("unshare"):
        return False
    r = subprocess.run(["unshare", "-rm", "sh", "-c", "mount -t tmpfs -o size=1m none /mnt || mount -t tmpfs -o "
                        "size=1m none /tmp"], capture_output=True, timeout=30)
    return r.returncode == 0


def failed_saves(last_good_iteration: int) -> int:
    """Checkpoint writes after the last good one: every EVERY iterations, and the final save."""
    return len([i for i in range(EVERY, K + 1, EVERY) if i > last_good_iteration]) + 1


def check_resumes(ckpt: Path, tmp_path: Path) -> None:
    """The last good checkpoint goes on to the end on a healthy disk."""
    runs = tmp_path / "healthy"
    r = subprocess.run([sys.executable, str(SCRIPT), *TINY, "--runs-dir", str(runs), "--resume", str(ckpt)],
                       capture_output=True, text=True, timeout=600, cwd=ROOT)
    assert r.returncode == 0, r.stdout + r.stderr
    assert "resumed" in r.stdout and "note:" not in r.stderr, r.stdout + r.stderr
    final = torch.load(runs / ckpt.parent.name / "checkpoint.pt", weights_only=True)
    assert final["global_step"] == K * N * T


@pytest.mark.skipif(not tmpfs_possible(), reason="cannot mount a tmpfs in a user namespace here")
@pytest.mark.slow  # tens of seconds on 2 cores: left out of the default run
def test_full_disk_training_goes_on_and_the_last_good_checkpoint_resumes(tmp_path):
    out, runs = tmp_path / "out", tmp_path / "mnt"
    (out / "runs").mkdir(parents=True)
    runs.mkdir()
    script = tmp_path / "fill_up.sh"
    script.write_text(FILL_UP)
    env = {"PATH": "/usr/bin:/bin", "RUNS": str(runs), "OUT": str(out), "PYTHON": sys.executable,
           "SCRIPT": str(SCRIPT), "HOME": str(Path.home())}
    r = subprocess.run(["unshare", "-rm", "sh", str(script), *TINY], capture_output=True, text=True, timeout=900,
                       cwd=ROOT, env=env)
    assert r.returncode == 0, r.stdout + r.stderr
    stdout, stderr = (out / "stdout").read_text(), (out / "stderr").read_text()
    assert (out / "rc").read_text().strip() == "0", stdout + stderr
    assert "Traceback" not in stderr, stderr
    assert f"done: step {K * N * T:,}" in stdout, stdout + stderr  # reached its end
    assert "this step's was not written" in stdout  # and does not pass the last good checkpoint off as the final
    (ckpt,) = (out / "runs").glob("*/checkpoint.pt")
    good = torch.load(ckpt, weights_only=True)  # intact: it loads
    assert 1 <= good["iteration"] < K
    warnings = [line for line in stderr.splitlines() if line.startswith("warning: checkpoint not written")]
    assert len(warnings) == failed_saves(good["iteration"]), stderr
    for line in warnings:
        assert "checkpoint.pt: No space left on device" in line and "last good checkpoint" in line
    other = [line for line in stderr.splitlines() if line.strip() and line not in warnings
             and not line.startswith(("warning: TensorBoard logs not written", "note: TensorBoard logs"))]
    assert not other, other
    assert not list(ckpt.parent.glob(".*.tmp")), "a temporary file was left behind"
    check_resumes(ckpt, tmp_path)


@pytest.mark.slow
def test_file_size_limit_every_save_fails_and_the_resumed_checkpoint_survives(tmp_path):
    """RLIMIT_FSIZE (SIGXFSZ ignored: writes fail with EFBIG) below a checkpoint's size: a resumed run
    can write no checkpoint at all, goes on to its end, and the checkpoint it resumed from survives."""
    runs = tmp_path / "runs"
    half = [*TINY[:-1], str(K // 2 * N * T)]
    r = subprocess.run([sys.executable, str(SCRIPT), *half, "--runs-dir", str(runs)], capture_output=True, text=True,
                       timeout=600, cwd=ROOT)
    assert r.returncode == 0, r.stdout + r.stderr
    (ckpt,) = runs.glob("*/checkpoint.pt")
    before = ckpt.read_bytes()
    limit = len(before) // 2

    def limit_file_size() -> None:
        signal.signal(signal.SIGXFSZ, signal.SIG_IGN)
        resource.setrlimit(resource.RLIMIT_FSIZE, (limit, limit))

    r = subprocess.run([sys.executable, str(SCRIPT), *TINY, "--runs-dir", str(runs), "--resume", str(ckpt)],
                       capture_output=True, text=True, timeout=600, cwd=ROOT, preexec_fn=limit_file_size)
    assert r.returncode == 0, r.stdout + r.stderr
    assert "Traceback" not in r.stderr and f"done: step {K * N * T:,}" in r.stdout
    warnings = [line for line in r.stderr.splitlines() if line.startswith("warning: checkpoint not written")]
    assert len(warnings) == failed_saves(K // 2) and all("File too large" in w for w in warnings), r.stderr
    assert ckpt.read_bytes() == before
    assert not list(ckpt.parent.glob(".*.tmp"))
    check_resumes(ckpt, tmp_path)


# ------------------------------------------------------------------------------------------ in-process


def test_runs_started_together_get_their_own_folders(tmp_path):
    """A sweep: 32 runs claim a folder with the same prefix at the same moment (threads released by one
    barrier); each gets its own."""
    import threading

    from taichi_city.rl.checkpoint import claim_run_dir

    barrier, got = threading.Barrier(32), []

    def claim() -> None:
        barrier.wait()
        got.append(claim_run_dir(tmp_path, "city__exp__1"))

    threads = [threading.Thread(target=claim) for _ in range(32)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert len(set(got)) == 32 and all(p.is_dir() and p.parent == tmp_path for p in got)


def test_concurrent_writers_never_leave_a_mixed_checkpoint(tmp_path):
    """Eight writers save different states to one path at once: the file afterwards is one of them whole,
    and no temporary file is left."""
    import threading

    from taichi_city.rl.checkpoint import save_checkpoint

    path = tmp_path / "checkpoint.pt"
    barrier = threading.Barrier(8)
    results = []

    def write(i: int) -> None:
        barrier.wait()
        results.append(save_checkpoint(path, {"who": i, "w": torch.full((50_000,), float(i))}))

    threads = [threading.Thread(target=write, args=(i,)) for i in range(8)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert results == [True] * 8
    state = torch.load(path, weights_only=True)
    assert torch.equal(state["w"], torch.full((50_000,), float(state["who"])))
    assert [p.name for p in tmp_path.iterdir()] == ["checkpoint.pt"]


def test_a_failed_write_warns_once_and_returns_false(tmp_path):
    from taichi_city.rl.checkpoint import save_checkpoint

    blocker = tmp_path / "a_file"
    blocker.write_text("x")
    said: list[str] = []
    assert save_checkpoint(blocker / "run" / "checkpoint.pt", {"x": 1}, say=said.append) is False
    assert len(said) == 1 and str(blocker / "run" / "checkpoint.pt") in said[0] and "Not a directory" in said[0]
    assert "there is no earlier checkpoint" in said[0]
