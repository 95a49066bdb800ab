"""What the machine can do, and the one place that picks the numeric precision from it.

Reduced precision only pays off where the hardware has kernels for it. On CUDA that is bf16 (fp16 on GPUs
without bf16). On a CPU it is bf16 with AMX or AVX-512-bf16: there oneDNN runs bf16 convolutions and matrix
products natively; without them (AVX2-only CPUs, older AVX-512 Xeons) bf16 is emulated through fp32 and
autocast makes the CNN trunks slower than plain fp32 channels-last. So precision is chosen at run time from
the device a module runs on (:func:`autocast_dtype`), never frozen into a preset or a checkpoint.

:func:`machine_info` describes the machine for results files (every benchmark and report records it under
the key ``"machine"``); :func:`machine_line` names it in the Markdown beside them.
"""

from __future__ import annotations

import functools
import hashlib
import importlib.metadata
import os
import platform
import subprocess
import sys
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import torch

__all__ = [
    "cpu_has_bf16",
    "cpu_flags",
    "cpu_model_name",
    "autocast_dtype",
    "step_autocast_dtype",
    "machine_info",
    "machine_line",
    "load_average",
    "oversubscription_warning",
    "git_commit",
    "git_dirty",
    "git_label",
    "PRECISIONS",
    "RELEVANT_CPU_FLAGS",
]

PRECISIONS = ("auto", "bf16", "fp16", "fp32")

#: /proc/cpuinfo flags that decide which kernels torch / oneDNN can use (recorded by :func:`machine_info`).
RELEVANT_CPU_FLAGS = (
    "avx2",
    "fma",
    "f16c",
    "avx512f",
    "avx512bw",
    "avx512_vnni",
    "avx512_bf16",
    "avx512_fp16",
    "amx_tile",
    "amx_bf16",
    "amx_int8",
    "amx_fp16",
)

#: :func:`machine_info` records the full flags list up to this many characters, a digest of it always
_MAX_FLAGS_CHARS = 4000

_CPUINFO = Path("/proc/cpuinfo")


@functools.lru_cache(maxsize=1)
def _cpuinfo_first_block() -> dict[str, str]:
    """``key: value`` of the first processor's block of /proc/cpuinfo ({} where there is none)."""
    try:
        text = _CPUINFO.read_text(errors="replace")
    except OSError:
        return {}
    out: dict[str, str] = {}
    for line in text.splitlines():
        if not line.strip():
            if out:
                break
            continue
        key, sep, value = line.partition(":")
        if sep:
            out.setdefault(key.strip(), value.strip())
    return out


def cpu_flags() -> frozenset[str]:
    """The CPU feature flags the kernel reports (``flags`` on x86, ``Features`` on ARM); empty if unknown."""
    info = _cpuinfo_first_block()
    return frozenset((info.get("flags") or info.get("Features") or "").split())


def cpu_model_name() -> str:
    """The CPU's model name (``model name`` in /proc/cpuinfo, else what :mod:`platform` knows)."""
    info = _cpuinfo_first_block()
    for key in ("model name", "Model", "Hardware", "cpu model"):
        if info.get(key):
            return info[key]
    return platform.processor() or platform.machine() or "unknown"


def _torch_probe(name: str) -> bool | None:
    """One of torch's private ``torch.cpu._is_*_supported`` probes; None where this torch lacks it."""
    probe = getattr(torch.cpu, name, None)
    if probe is None:
        return None
    try:
        return bool(probe())
    except Exception:  # a private API: any failure means "cannot tell"
        return None


@functools.lru_cache(maxsize=1)
def cpu_has_bf16() -> bool:
    """True when this CPU runs bf16 matrix products and convolutions natively (AMX or AVX-512-bf16).

    Asks torch first (its probes also check that the OS enabled the AMX tile state); where this torch has
    neither probe, reads the ``amx_bf16`` / ``avx512_bf16`` flags of /proc/cpuinfo. Cached: the answer does not
    change while the process runs."""
    probes = [_torch_probe("_is_amx_tile_supported"), _torch_probe("_is_avx512_bf16_supported")]
    known = [p for p in probes if p is not None]
    if known:
        return any(known)
    return bool({"amx_bf16", "avx512_bf16"} & cpu_flags())


def autocast_dtype(device: torch.device | str, precision: str = "auto") -> torch.dtype | None:
    """The autocast dtype for ``precision`` on ``device``; None means full fp32 (no autocast).

    ``"fp32"`` -> None; ``"bf16"`` / ``"fp16"`` -> that dtype whatever the hardware; ``"auto"``: on CUDA bf16
    where the GPU supports it, else fp16; on a CPU bf16 only when :func:`cpu_has_bf16`, else None (fp32, where
    channels-last convolutions are the fast path). Other device types (mps, ...) get None under ``"auto"``.
    This is the decision for the CNN trunks (:class:`viola_rl.modules.PolicyConfig` ``cnn_autocast``)."""
    if precision not in PRECISIONS:
        raise ValueError(f"precision must be one of {PRECISIONS}, got {precision!r}")
    if precision == "fp32":
        return None
    if precision == "bf16":
        return torch.bfloat16
    if precision == "fp16":
        return torch.float16
    device = torch.device(device)
    if device.type == "cuda":
        return torch.bfloat16 if torch.cuda.is_bf16_supported() else torch.float16
    if device.type == "cpu":
        return torch.bfloat16 if cpu_has_bf16() else None
    return None


def step_autocast_dtype(device: torch.device | str, precision: str = "auto") -> torch.dtype | None:
    """The autocast dtype around a whole training step (the trainer's outer autocast).

    As :func:`autocast_dtype`, except ``"auto"`` on a CPU: None there. On a CPU reduced precision pays off
    for the convolutions only, and the CNN trunks decide that for themselves (same function, per device), so
    the transformer, the heads and the GMM likelihood stay in fp32."""
    device = torch.device(device)
    if precision == "auto" and device.type == "cpu":
        return None
    return autocast_dtype(device, precision)


def _version(dist: str) -> str | None:
    try:
        return importlib.metadata.version(dist)
    except importlib.metadata.PackageNotFoundError:
        return None


def _git(*args: str) -> str | None:
    """``git <args>`` in the checkout this package lives in: its stripped stdout, or None (not a checkout, no git)."""
    root = Path(__file__).resolve().parent.parent
    try:
        out = subprocess.run(
            ["git", *args], cwd=root, capture_output=True, text=True, timeout=10, check=False
        )
    except (OSError, subprocess.SubprocessError):
        return None
    return out.stdout.strip() if out.returncode == 0 else None


def git_commit() -> str | None:
    """``git rev-parse HEAD`` of the checkout this package lives in (None when it is not one, or no git)."""
    return _git("rev-parse", "HEAD") or None


def git_dirty() -> bool | None:
    """Whether tracked files of that checkout differ from its HEAD (None when it is not a checkout).

    Untracked files do not count: the generated outputs a run writes into its checkout are not code."""
    status = _git("status", "--porcelain", "--untracked-files=no")
    return None if status is None else bool(status)


def git_label() -> str:
    """The commit a results file names: the full hash, with ``+dirty`` when tracked files were modified,
    or ``unknown`` outside a checkout."""
    commit = git_commit()
    if commit is None:
        return "unknown"
    return commit + ("+dirty" if git_dirty() else "")


def load_average() -> list[float] | None:
    """The 1-, 5- and 15-minute load averages, rounded to 0.01 (None where the platform has none)."""
    try:
        return [round(x, 2) for x in os.getloadavg()]
    except (OSError, AttributeError):  # not on every platform
        return None


def oversubscription_warning(threads: int | None = None, cores: int | None = None) -> str | None:
    """A warning when this process runs several torch threads on a CPU that other work already fills, else None.

    The CPU kernels' threads meet at a barrier after each operation, so one thread the scheduler parks (behind
    another job, and more so at a lower priority) stalls them all, and every step waits for it: give each job
    of a shared machine one thread (``--threads 1``, ``torch.set_num_threads(1)`` or ``OMP_NUM_THREADS=1``).
    Judged from the 1-minute load average (runnable processes): busy when it is at least the cores plus this
    process's own threads, more than this process and the stage before it (e.g. collection workers) explain."""
    threads = torch.get_num_threads() if threads is None else int(threads)
    cores = (os.cpu_count() or 1) if cores is None else int(cores)
    load = load_average()
    if threads <= 1 or load is None or load[0] < cores + threads:
        return None
    return (
        f"the CPU is already busy (1-minute load average {load[0]} on {cores} cores) and this process runs "
        f"{threads} torch threads: each step waits for the slowest thread, which other jobs delay. Beside other "
        "jobs use one thread per process (--threads 1, torch.set_num_threads(1) or OMP_NUM_THREADS=1)"
    )


def _dtype_name(dtype: torch.dtype | None) -> str | None:
    return None if dtype is None else str(dtype).removeprefix("torch.")


def machine_info(device: torch.device | str = "cpu", precision: str = "auto") -> dict[str, Any]:
    """A description of this machine and software for results files (plain JSON values).

    CPU model, the :data:`RELEVANT_CPU_FLAGS` as present / absent, the full flags list (sorted, space-separated;
    None when very long) and its digest, core count, platform, library versions (read from package metadata,
    so nothing is imported), what :func:`autocast_dtype` picks for ``precision`` on ``device`` and on the CPU,
    torch's thread count, the load average and the git commit of this checkout."""
    flags = cpu_flags()
    listed = " ".join(sorted(flags))
    chosen = autocast_dtype(device, precision)
    cuda = torch.cuda.is_available()
    return {
        "cpu": cpu_model_name(),
        "cpu_flags": {name: name in flags for name in RELEVANT_CPU_FLAGS},
        "cpu_flags_all": listed if len(listed) <= _MAX_FLAGS_CHARS else None,
        "cpu_flags_sha256": hashlib.sha256(listed.encode()).hexdigest()[:16] if listed else None,
        "cpu_has_bf16": cpu_has_bf16(),
        "cpu_count": os.cpu_count(),
        "platform": platform.platform(),
        "machine": platform.machine(),
        "python": sys.version.split()[0],
        "torch": torch.__version__,
        "torchrl": _version("torchrl"),
        "tensordict": _version("tensordict"),
        "robosuite": _version("robosuite"),
        "mujoco": _version("mujoco"),
        "numpy": _version("numpy"),
        "cuda_device": torch.cuda.get_device_name(0) if cuda else None,
        "device": str(torch.device(device)),
        "precision": precision,
        "autocast_dtype": _dtype_name(chosen),
        "cpu_autocast_dtype": _dtype_name(autocast_dtype("cpu", precision)),
        "bf16_autocast": chosen is torch.bfloat16,
        "torch_num_threads": torch.get_num_threads(),
        "load_average": load_average(),
        "git_commit": git_commit(),
        "git_dirty": git_dirty(),
    }


def machine_line(info: Mapping[str, Any]) -> str:
    """The machine of a :func:`machine_info` record as one Markdown sentence fragment, for results tables.

    ``CPU: <model> (<cores> cores; <relevant flags present>; flags sha256 <digest>; bf16 kernels: yes|no)``,
    the GPU where there was one, the device and precision with the autocast dtype they gave, and torch. A key
    that a record from an older run lacks reads ``?``; commit and load average are left to the caller."""
    flags = info.get("cpu_flags")
    present = " ".join(n for n in RELEVANT_CPU_FLAGS if flags.get(n)) if isinstance(flags, Mapping) else "?"
    bf16 = {True: "yes", False: "no"}.get(info.get("cpu_has_bf16"), "?")
    present = present or "no AVX2, AVX-512 or AMX"
    cpu = (
        f"CPU: {info.get('cpu', '?')} ({info.get('cpu_count', '?')} cores; {present}; "
        f"flags sha256 {info.get('cpu_flags_sha256') or '?'}; bf16 kernels: {bf16})"
    )
    gpu = f"; GPU: {info['cuda_device']}" if info.get("cuda_device") else ""
    autocast = info.get("autocast_dtype") or ("fp32" if "autocast_dtype" in info else "?")
    return (
        f"{cpu}{gpu}; device {info.get('device', '?')}, precision {info.get('precision', '?')} "
        f"(autocast: {autocast}); torch {info.get('torch', '?')}"
    )


#: ``PolicyConfig.cnn_autocast`` for each ``TrainConfig.precision``. "auto" leaves it to the hardware at run time
#: (:func:`viola_rl.hardware.autocast_dtype`); "fp16" runs the trunks under the training step's fp16 autocast
#: rather than a nested bf16 one that would override it.
_CNN_AUTOCAST: dict[str, bool | None] = {"auto": None, "fp32": False, "bf16": True, "fp16": False}


def cnn_autocast_for(precision: str) -> bool | None:
    """The ``PolicyConfig.cnn_autocast`` a run with ``TrainConfig.precision`` gets unless it sets one."""
    if precision not in _CNN_AUTOCAST:
        raise ValueError(f"precision must be one of {sorted(_CNN_AUTOCAST)}, got {precision!r}")
    return _CNN_AUTOCAST[precision]


def saved_policy_config(data: dict[str, Any]) -> dict[str, Any]:
    """The ``policy_config`` of a :meth:`VIOLA.save` payload, ready to rebuild the policy from, without a
    ``cnn_autocast`` that was only derived from the training precision (so the loading agent derives it again,
    from its own precision: under "auto" the hardware it runs on decides).

    Files saved before precision was chosen at run time (no ``cnn_autocast_at_runtime`` key) hold
    ``precision != "fp32"`` there: True for every "auto" run, whatever the machine. That value is dropped, so
    such a checkpoint acts in fp32 on a CPU without bf16 kernels and in bf16 on one with them. A value that
    differs from the derived one was set on purpose and is kept."""
    config = dict(data["policy_config"])
    precision = dict(data.get("train_config") or {}).get("precision", "auto")
    if data.get("cnn_autocast_at_runtime"):
        derived = _CNN_AUTOCAST.get(precision)
    else:
        derived = precision != "fp32"  # the rule those files were written with
    if "cnn_autocast" in config and config["cnn_autocast"] == derived:
        config.pop("cnn_autocast")
    return config
