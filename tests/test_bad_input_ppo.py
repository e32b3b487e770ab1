"""agents/ppo_taichi.py with bad arguments and bad checkpoints, as a careless or hostile user runs it.

Each case must exit with a non-zero status and exactly one line on stderr that names the argument or
the file, with no traceback, within bounded time and memory. Every case runs in its own process
under an address-space limit (RLIMIT_AS), so a regression that tries to allocate a huge env fails the
test instead of taking the machine down.

Speed: a fresh Python spends about 4 s importing torch and Taichi, and there are over 40 cases. So the
cases are forked from one process that has imported the script (a zygote, as Android starts apps):
each child sets its limits, points fd 1 and 2 at files, sets `sys.argv` and calls the script's
`main()`, and ends as the interpreter would (a `SystemExit` message on stderr and status 1; an
uncaught exception's traceback and status 1). One case also runs as a plain subprocess, to show the zygote
reports what a user sees.
"""

from __future__ import annotations

import json
import os
import pickle
import resource
import subprocess
import sys
import textwrap
from pathlib import Path

import pytest
import torch

ROOT = Path(__file__).resolve().parents[1]
SCRIPT = ROOT / "agents" / "ppo_taichi.py"
CITY = "cities/curriculum/01_1_building.json"
BODY_CKPT = ROOT / "checkpoints" / "ppo_body_one_building.pt"  # body preset (the training runs below name it)
PAPER_CKPT = ROOT / "checkpoints" / "ppo_one_building.pt"  # paper preset
EXTRA_AS = 3 * 2**30  # address space a case may add to what the imports took (bytes)
CASE_TIMEOUT_S = 60.0
MAX_CASE_S = 30.0  # a bad argument is refused at once; 30 s leaves room for a busy shared host
MAX_RSS_KB = 2_500_000

ZYGOTE = textwrap.dedent(r"""
    import importlib.util, json, os, resource, sys, time, traceback
    spec = importlib.util.spec_from_file_location("ppo_taichi", sys.argv[1])
    ppo = importlib.util.module_from_spec(spec)
    sys.modules["ppo_taichi"] = ppo
    spec.loader.exec_module(ppo)
    vm = int(open("/proc/self/status").read().split("VmSize:")[1].split()[0]) * 1024
    print("@@ " + json.dumps({"ready": True, "vm": vm}), flush=True)
    for line in sys.stdin:
        req = json.loads(line)
        t0 = time.monotonic()
        pid = os.fork()
        if pid == 0:
            try:
                for fd, name in ((1, "stdout"), (2, "stderr")):
                    os.dup2(os.open(req[name], os.O_WRONLY | os.O_CREAT | os.O_TRUNC), fd)
                resource.setrlimit(resource.RLIMIT_AS, (req["as_limit"], req["as_limit"]))
                os.chdir(req["cwd"])
                sys.argv = [req["script"]] + req["argv"]
                code = 0
                try:
                    ppo.main()
                except SystemExit as e:  # what the interpreter does with it
                    if e.code is None:
                        code = 0
                    elif isinstance(e.code, int):
                        code = e.code
                    else:
                        print(e.code, file=sys.stderr)
                        code = 1
                except BaseException:
                    traceback.print_exc()
                    code = 1
                sys.stdout.flush()
                sys.stderr.flush()
            finally:
                os._exit(locals().get("code", 70))
        status, rss, timed_out = None, 0, False
        while status is None:
            done, st, ru = os.wait4(pid, os.WNOHANG)
            if done:
                status, rss = st, ru.ru_maxrss
            elif time.monotonic() - t0 > req["timeout"]:
                os.kill(pid, 9)
                timed_out = True
            else:
                time.sleep(0.005)
        print("@@ " + json.dumps({"rc": os.waitstatus_to_exitcode(status), "rss_kb": rss, "timed_out": timed_out,
                                  "wall_s": time.monotonic() - t0}), flush=True)
""")


class Zygote:
    """One process that has imported the PPO script and forks a child per command line."""

    def __init__(self, workdir: Path):
        self.workdir = workdir
        self.proc = subprocess.Popen([sys.executable, "-c", ZYGOTE, str(SCRIPT)], stdin=subprocess.PIPE,
                                     stdout=subprocess.PIPE, text=True, cwd=ROOT)
        ready = self._reply()
        self.as_limit = ready["vm"] + EXTRA_AS
        self.n = 0

    def _reply(self) -> dict:
        for line in self.proc.stdout:
            if line.startswith("@@ "):
                return json.loads(line[3:])
        raise RuntimeError("the zygote ended")

    def run(self, *argv: str) -> dict:
        self.n += 1
        out, err = self.workdir / f"{self.n}.out", self.workdir / f"{self.n}.err"
        self.proc.stdin.write(json.dumps({"argv": list(argv), "stdout": str(out), "stderr": str(err), "cwd": str(ROOT),
                                          "script": str(SCRIPT), "as_limit": self.as_limit,
                                          "timeout": CASE_TIMEOUT_S}) + "\n")
        self.proc.stdin.flush()
        result = self._reply()
        result["stdout"], result["stderr"] = out.read_text(), err.read_text()
        return result

    def close(self) -> None:
        self.proc.stdin.close()
        self.proc.wait(timeout=30)


@pytest.fixture(scope="module")
def zygote(tmp_path_factory):
    z = Zygote(tmp_path_factory.mktemp("zygote"))
    yield z
    z.close()


@pytest.fixture(scope="module")
def files(tmp_path_factory) -> dict[str, Path]:
    """Bad checkpoints, bad building orders and a file where a folder is expected."""
    d = tmp_path_factory.mktemp("bad")
    good = BODY_CKPT.read_bytes()
    ckpt = torch.load(BODY_CKPT, weights_only=True)
    out: dict[str, Path] = {}

    def write(name: str, data: bytes) -> None:
        out[name] = d / name
        out[name].write_bytes(data)

    def save(name: str, obj: object) -> None:
        out[name] = d / name
        torch.save(obj, out[name])

    write("empty.pt", b"")
    write("truncated.pt", good[: len(good) // 2])
    write("random.pt", os.urandom(4096))
    write("text.pt", "a checkpoint? ünïcode\n".encode("latin-1"))
    write("raw_pickle.pt", pickle.dumps({"agent": {}}))
    out["folder.pt"] = d / "folder.pt"
    out["folder.pt"].mkdir()
    save("list.pt", [1, 2, 3])
    save("no_optimizer.pt", {k: v for k, v in ckpt.items() if k != "optimizer"})
    save("negative_step.pt", dict(ckpt, global_step=-5))
    save("wrong_hidden.pt", dict(ckpt, args=dict(ckpt["args"], hidden=10**9)))
    save("bad_env_config.pt", dict(ckpt, env_config={"ray_range": "far"}))
    save("traversal.pt", dict(ckpt, args=dict(ckpt["args"], run_name="../../../../tmp/escaped_run")))
    save("absolute.pt", dict(ckpt, args=dict(ckpt["args"], run_name=str(d / "absolute_run"))))
    save("numeric_name.pt", dict(ckpt, args=dict(ckpt["args"], run_name=12)))
    out["marker"] = d / "pwned"

    class Payload:  # runs a shell command when unpickled without weights_only
        def __reduce__(self):
            return (os.system, (f"touch {out['marker']}",))

    save("hostile.pt", dict(ckpt, agent=Payload()))
    (d / "order_missing.json").unlink(missing_ok=True)
    out["order_missing"] = d / "order_missing.json"
    write("order_not_json.json", b"{order: [0]")
    write("order_not_list.json", b'{"order": "first"}')
    write("order_not_perm.json", b'{"order": [0, 0]}')
    write("order_floats.json", b'[0.5]')
    write("a_file", b"x")
    city = json.dumps(str(ROOT / CITY))
    write("manifest_number_name.json", f'{{"stages": [{{"name": 5, "city": {city}}}]}}'.encode())
    write("manifest_no_stages.json", b'{"name": "x"}')
    write("manifest_missing_city.json", b'{"stages": [{"name": "a", "city": "no/such/city.json"}]}')
    write("manifest_latin1.json", '{"stages": [{"name": "caf\u00e9"}]}'.encode("latin-1"))
    write("manifest_binary.json", bytes(range(256)) * 4)
    write("manifest_nested.json", b"[" * 100_000 + b"]" * 100_000)
    write("manifest_huge_int.json", b'{"stages": ' + b"9" * 5000 + b"}")
    write("manifest_size_mismatch.json", f'{{"stages": [{{"name": "a", "city": {city}, "size": [1, 2, 3]}}]}}'.encode())
    return out


def base(tmp: Path) -> list[str]:
    return ["--city", CITY, "--num-envs", "8", "--num-steps", "4", "--num-minibatches", "2", "--hidden", "32",
            "--no-progress", "--runs-dir", str(tmp / "runs"), "--seed", "0", "--obs-preset", "body"]


def assert_refused(r: dict, *names: str) -> str:
    """Non-zero exit, one line on stderr naming each of `names`, no traceback, bounded time and memory."""
    err = r["stderr"]
    assert not r["timed_out"], f"timed out; stderr: {err[-2000:]}"
    assert r["rc"] != 0, f"exit 0; stdout: {r['stdout'][-2000:]}"
    assert "Traceback" not in err, err[-3000:]
    lines = [line for line in err.splitlines() if line.strip()]
    assert len(lines) == 1, err[-3000:]
    for name in names:
        assert name in lines[0], (name, lines[0])
    assert r["wall_s"] < MAX_CASE_S, r["wall_s"]
    assert r["rss_kb"] < MAX_RSS_KB, r["rss_kb"]
    return lines[0]


# ------------------------------------------------------------------------------------------ arguments

TRAIN_CASES = [
    (["--num-envs", "0"], ["--num-envs 0", "at least 1"]),
    (["--num-envs", "-3"], ["--num-envs -3"]),
    (["--num-steps", "0"], ["--num-steps 0"]),
    (["--num-minibatches", "0"], ["--num-minibatches 0"]),
    (["--num-minibatches", "3"], ["--num-minibatches 3", "divide"]),
    (["--learning-rate", "-1"], ["--learning-rate -1"]),
    (["--learning-rate", "nan"], ["--learning-rate nan"]),
    (["--learning-rate", "inf"], ["--learning-rate inf"]),
    (["--checkpoint-every", "0"], ["--checkpoint-every 0"]),
    (["--update-epochs", "0"], ["--update-epochs 0"]),
    (["--episodes", "0"], ["--episodes 0"]),  # an evaluation option, but checked in every mode
    (["--total-timesteps", "0"], ["--total-timesteps 0", "nothing to train"]),
    (["--total-timesteps", "-10"], ["--total-timesteps -10"]),
    (["--seed", "-1"], ["--seed -1"]),
    (["--gamma", "1.5"], ["--gamma 1.5"]),
    (["--gae-lambda", "-0.1"], ["--gae-lambda -0.1"]),
    (["--clip-coef", "0"], ["--clip-coef 0"]),
    (["--max-grad-norm", "nan"], ["--max-grad-norm nan"]),
    (["--hidden", "0"], ["--hidden 0"]),
    (["--layers", "-1"], ["--layers -1"]),
    (["--steps-per-cell", "0"], ["--steps-per-cell 0"]),
    (["--curriculum-threshold", "2"], ["--curriculum-threshold 2"]),
    (["--reward-scale", "-1"], ["--reward-scale -1"]),
    (["--ray-azimuths-deg", "nan"], ["--ray-azimuths-deg nan"]),
    (["--start-stage", "5"], ["--start-stage 5"]),
    (["--exp-name", "../../outside"], ["--exp-name", "folder name"]),
    (["--exp-name", "a/b"], ["--exp-name"]),
    (["--resume", str(BODY_CKPT), "--init-from", str(BODY_CKPT)], ["--init-from", "--resume"]),
    (["--city", "cities/no_such_city.json"], ["--city", "no_such_city.json"]),
    (["--city", "README.md"], ["--city", "README.md"]),
]


@pytest.mark.parametrize("extra, names", TRAIN_CASES, ids=[" ".join(c[0])[:40] for c in TRAIN_CASES])
def test_bad_training_argument(zygote, tmp_path, extra, names):
    assert_refused(zygote.run(*base(tmp_path), *extra), *names)
    assert not (tmp_path / "runs").exists() or not any((tmp_path / "runs").iterdir()), "work started"


@pytest.mark.skipif(torch.cuda.is_available(), reason="this machine has a GPU")
@pytest.mark.parametrize("mode", ["train", "eval"])
def test_cuda_without_a_gpu(zygote, tmp_path, mode):
    argv = base(tmp_path) if mode == "train" else eval_args(tmp_path)
    assert_refused(zygote.run(*argv, "--device", "cuda"), "--device cuda", "--device cpu")


def test_huge_num_envs_is_refused_before_allocating(zygote, tmp_path):
    # the env state and rollout of 10^9 drones would be tens of TB: refused from the estimate
    line = assert_refused(zygote.run(*base(tmp_path), "--num-envs", str(10**9)), "--num-envs 1000000000", "memory")
    assert "GB" in line


def test_huge_eval_episodes_are_refused_before_allocating(zygote, tmp_path):
    r = zygote.run("--eval", "--checkpoint", str(BODY_CKPT), "--city", CITY, "--episodes", str(10**9),
                   "--stochastic", "--out", str(tmp_path / "eval"))
    assert_refused(r, "--episodes 1000000000", "memory")


def test_memory_limit_is_real(zygote, tmp_path):
    """The address-space limit the cases run under does stop a large allocation (so the memory cases
    would fail, not swap, if the check regressed)."""
    prog = tmp_path / "alloc.py"
    prog.write_text("import numpy as np\nnp.ones(2**33, dtype=np.uint8)\n")
    lim = zygote.as_limit
    r = subprocess.run([sys.executable, str(prog)], capture_output=True, text=True, timeout=60,
                       preexec_fn=lambda: resource.setrlimit(resource.RLIMIT_AS, (lim, lim)))
    assert r.returncode != 0 and "MemoryError" in r.stderr


@pytest.mark.parametrize("where", ["file", "under_file"])
def test_unwritable_runs_dir(zygote, files, tmp_path, where):
    target = files["a_file"] if where == "file" else files["a_file"] / "runs"
    args = [a if a != str(tmp_path / "runs") else str(target) for a in base(tmp_path)]
    assert_refused(zygote.run(*args), "--runs-dir", str(target))


@pytest.mark.skipif(os.geteuid() == 0, reason="root writes in read-only folders")
def test_read_only_runs_dir(zygote, tmp_path):
    ro = tmp_path / "ro"
    ro.mkdir()
    ro.chmod(0o500)
    try:
        args = [a if a != str(tmp_path / "runs") else str(ro / "runs") for a in base(tmp_path)]
        assert_refused(zygote.run(*args), "--runs-dir")
    finally:
        ro.chmod(0o700)


@pytest.mark.parametrize("name, what", [("order_missing", "cannot read"), ("order_not_json.json", "not valid JSON"),
                                        ("order_not_list.json", "order"),
                                        ("order_not_perm.json", "each of the 1 buildings"), ("order_floats.json", "order")])
def test_bad_building_order(zygote, files, tmp_path, name, what):
    line = assert_refused(zygote.run(*base(tmp_path), "--building-order", str(files[name])), "--building-order", what)
    assert str(files[name]) in line


MANIFESTS = [("manifest_number_name.json", "stages[0].name"), ("manifest_no_stages.json", "stages"),
             ("manifest_missing_city.json", "no/such/city.json"), ("manifest_latin1.json", "UTF-8"),
             ("manifest_binary.json", "UTF-8"), ("manifest_nested.json", "manifest_nested.json"),
             ("manifest_huge_int.json", "manifest_huge_int.json"), ("manifest_size_mismatch.json", "stages[0].size")]


@pytest.mark.parametrize("name, what", MANIFESTS, ids=[m[0] for m in MANIFESTS])
def test_bad_curriculum_manifest(zygote, files, tmp_path, name, what):
    argv = [a for a in base(tmp_path) if a not in ("--city", CITY)]
    assert_refused(zygote.run(*argv, "--curriculum", str(files[name])), "--curriculum", str(files[name]), what)


# ------------------------------------------------------------------------------------------ --eval


def eval_args(tmp: Path, ckpt: Path | str = BODY_CKPT) -> list[str]:
    return ["--eval", "--checkpoint", str(ckpt), "--city", CITY, "--episodes", "2", "--out", str(tmp / "eval"),
            "--no-progress", "--no-export"]


EVAL_CASES = [
    (["--episodes", "0"], ["--episodes 0"]),
    (["--obs-preset", "paper"], ["--obs-preset paper", "checkpoint"]),
    (["--ray-elevations-deg", "0"], ["--ray-elevations-deg 0.0", "checkpoint"]),
    (["--ray-azimuths-deg", "-45", "0", "45"], ["--ray-azimuths-deg", "checkpoint"]),
    (["--steps-per-cell", "0"], ["--steps-per-cell 0"]),
    (["--city", "cities/no_such_city.json"], ["--city", "no_such_city.json"]),
]


@pytest.mark.parametrize("extra, names", EVAL_CASES, ids=[" ".join(c[0])[:40] for c in EVAL_CASES])
def test_bad_eval_argument(zygote, tmp_path, extra, names):
    assert_refused(zygote.run(*eval_args(tmp_path), *extra), *names)
    assert not (tmp_path / "eval").exists(), "work started"


def test_eval_refuses_the_default_preset_against_a_paper_checkpoint(zygote, tmp_path):
    """`--obs-preset body` given explicitly conflicts with a paper checkpoint."""
    assert_refused(zygote.run(*eval_args(tmp_path, PAPER_CKPT), "--obs-preset", "body"), "--obs-preset body")


def test_eval_flies_the_checkpoints_preset_when_none_is_given(zygote, tmp_path):
    """A paper-preset checkpoint flies with no --obs-preset although the training default is nav."""
    r = zygote.run(*eval_args(tmp_path, PAPER_CKPT))
    assert r["rc"] == 0, r["stderr"][-2000:]
    summary = json.loads((tmp_path / "eval" / "summary.json").read_text())
    assert len(summary["episodes"]) == 1 and summary["policy"] == "greedy"  # one greedy flight: 2 would repeat it
    assert "flying 1, not 2" in r["stdout"] + r["stderr"]


def test_eval_needs_checkpoint_and_city(zygote, tmp_path):
    assert_refused(zygote.run("--eval", "--city", CITY, "--out", str(tmp_path / "e")), "--checkpoint")


@pytest.mark.parametrize("where", ["file", "under_file"])
def test_unwritable_eval_out(zygote, files, tmp_path, where):
    target = files["a_file"] if where == "file" else files["a_file"] / "eval"
    args = [a if a != str(tmp_path / "eval") else str(target) for a in eval_args(tmp_path)]
    assert_refused(zygote.run(*args), "--out", str(target))


# ------------------------------------------------------------------------------------------ checkpoints

BAD_CHECKPOINTS = [
    ("missing", "does not exist"), ("empty.pt", "empty"), ("truncated.pt", "truncated"),
    ("random.pt", "not a PyTorch checkpoint"), ("text.pt", "not a PyTorch checkpoint"),
    ("raw_pickle.pt", "not a PyTorch checkpoint"), ("folder.pt", "folder"), ("list.pt", "not a training checkpoint"),
    ("no_optimizer.pt", "optimizer"), ("negative_step.pt", "global_step"), ("wrong_hidden.pt", "agent"),
    ("bad_env_config.pt", "env_config"), ("hostile.pt", "refusing"),
]


@pytest.mark.parametrize("mode", ["resume", "init_from", "eval"])
@pytest.mark.parametrize("name, what", BAD_CHECKPOINTS, ids=[c[0] for c in BAD_CHECKPOINTS])
def test_bad_checkpoint(zygote, files, tmp_path, mode, name, what):
    path = files[name] if name in files else tmp_path / "no_such_checkpoint.pt"
    if mode == "eval":
        argv = eval_args(tmp_path, path)
    else:
        argv = [*base(tmp_path), f"--{mode.replace('_', '-')}", str(path), "--total-timesteps", "10000000"]
    line = assert_refused(zygote.run(*argv), str(path), what)
    assert not files["marker"].exists(), "the hostile checkpoint ran code"
    assert len(line) < 400


@pytest.mark.parametrize("name", ["traversal.pt", "absolute.pt", "numeric_name.pt"])
def test_resume_never_writes_outside_the_runs_dir(zygote, files, tmp_path, name):
    r = zygote.run(*base(tmp_path), "--resume", str(files[name]), "--total-timesteps", "10000000")
    assert_refused(r, str(files[name]), "run name")
    assert not (Path("/tmp") / "escaped_run").exists() and not (files[name].parent / "absolute_run").exists()


def test_resume_with_another_observation_layout(zygote, tmp_path):
    assert_refused(zygote.run(*base(tmp_path), "--resume", str(PAPER_CKPT), "--total-timesteps", "10000000"),
                   "refusing checkpoint", "observation layout")


def test_resume_past_the_end_has_nothing_to_train(zygote, tmp_path):
    step = torch.load(BODY_CKPT, weights_only=True)["global_step"]
    assert_refused(zygote.run(*base(tmp_path), "--resume", str(BODY_CKPT), "--total-timesteps", str(step)),
                   "--total-timesteps", "nothing to train")


# ------------------------------------------------------------------------------------------ the real thing


def test_plain_subprocess_agrees_with_the_zygote(zygote, files, tmp_path):
    """The same refusal from a plain `python agents/ppo_taichi.py ...` under the same memory limit."""
    argv = [*base(tmp_path), "--resume", str(files["hostile.pt"])]
    lim = zygote.as_limit
    r = subprocess.run([sys.executable, str(SCRIPT), *argv], capture_output=True, text=True, timeout=120, cwd=ROOT,
                       preexec_fn=lambda: resource.setrlimit(resource.RLIMIT_AS, (lim, lim)))
    z = zygote.run(*argv)
    assert r.returncode == z["rc"] != 0
    assert r.stderr.strip() == z["stderr"].strip() and "Traceback" not in r.stderr
    assert not files["marker"].exists()
