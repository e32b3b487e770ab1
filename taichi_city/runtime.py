"""Taichi start-up for entry points and test fixtures (the only places that call `ti.init`)."""

import taichi as ti

DEVICES = ("cpu", "cuda")


def init_taichi(device: str = "cpu", seed: int = 0) -> None:
    """Start Taichi on `device` ("cpu" or "cuda"); a clear error when CUDA is asked for but missing."""
    if device not in DEVICES:
        raise ValueError(f"device must be one of {DEVICES}, got {device!r}")
    arch = ti.cpu if device == "cpu" else ti.cuda
    ti.init(arch=arch, random_seed=seed, log_level=ti.ERROR, offline_cache=True)
    if device == "cuda" and ti.lang.impl.current_cfg().arch != ti.cuda:
        raise RuntimeError("--device cuda was asked for, but Taichi found no CUDA device")
