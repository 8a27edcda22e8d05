"""The compute precision, chosen from the hardware: `dtype="auto"` (the default) and `inference_bf16`.

The paper trains in bf16 (T7), which is fast only where the device computes bf16 natively. Elsewhere torch
emulates it, silently: a 1024³ matmul on a 2-core AMD EPYC with AVX2 ran at 66 GFLOP/s in fp32 and 0.9 in
bf16. So "auto" means bf16 where it is native and fp32 elsewhere; an explicit dtype is honoured as given, and
so is an autocast opened outside the policy (accelerate's mixed precision). docs/precision.md has the rule as
a table; `choose_precision` is that table, a pure function of what `probe_hardware` reads.
"""

import contextlib
import logging
import platform
from dataclasses import dataclass

import torch

logger = logging.getLogger(__name__)
DTYPES = {"bfloat16": torch.bfloat16, "float32": torch.float32}  # what `dtype` may ask for, besides "auto"


@dataclass(frozen=True)
class Hardware:
    """What the precision rule reads of the device the policy computes on."""

    device_type: str  # torch's: "cuda", "cpu", "mps", ...
    name: str  # "NVIDIA H100 80GB HBM3", "AMD EPYC", ...
    cuda_capability: tuple[int, int] | None = None  # CUDA compute capability
    cpu_isa: str | None = None  # torch's CPU kernel level: "AVX2", "AVX512", ...
    cpu_amx: bool = False  # Intel AMX tiles (bf16 matmul units)
    cpu_avx512_bf16: bool = False  # AVX512-BF16 (bf16 dot-product instructions)

    def native_bf16(self) -> tuple[bool, str]:
        """Whether this device computes bf16 matmuls natively, and the capability that says so."""
        if self.device_type == "cuda":
            major, minor = self.cuda_capability
            if (major, minor) >= (8, 0):
                return True, f"compute capability {major}.{minor} has bf16 tensor cores"
            # torch.cuda.is_bf16_supported() answers True here too: it counts emulation
            return False, f"compute capability {major}.{minor} < 8.0 has no bf16 units"
        if self.device_type == "cpu":
            if self.cpu_amx or self.cpu_avx512_bf16:
                return True, f"{self.cpu_isa} with {'AMX' if self.cpu_amx else 'AVX512-BF16'}"
            # AVX-512 without bf16 units: oneDNN emulates bf16 through fp32 (docs/precision.md)
            return False, f"{self.cpu_isa} without AMX or AVX512-BF16 emulates bf16"
        return False, f"bf16 on {self.device_type} is not verified"

    def __str__(self) -> str:
        return f"{self.device_type} ({self.name})"


@dataclass(frozen=True)
class Precision:
    """What the loss computes in: `autocast` is the dtype of the autocast the policy opens (None: it opens
    none, either fp32 or an outer autocast already on); `log` is the one INFO line; `warning` is set when an
    explicit bf16 takes the slow path."""

    dtype: torch.dtype
    autocast: torch.dtype | None
    log: str
    warning: str | None = None


def choose_precision(requested: str, hardware: Hardware, outer: torch.dtype | None = None) -> Precision:
    """The rule. `requested`: the config's dtype ("auto", "bfloat16", "float32"); `outer`: the dtype of an
    autocast already open around the policy (accelerate's, a user's), or None."""
    native, why = hardware.native_bf16()
    if requested == "auto":
        dtype, said = (torch.bfloat16, "native") if native else (torch.float32, "not native")
        reason = f"policy.dtype=auto and bf16 is {said} on {hardware}: {why}"
    else:
        dtype, reason = DTYPES[requested], f"policy.dtype={requested}, as asked ({hardware}: {why})"
    warning = None
    if dtype == torch.bfloat16 and requested == "bfloat16" and not native:
        warning = (
            f"policy.dtype=bfloat16 on {hardware} is the slow path: {why}, so its matmuls run many times "
            "slower than in fp32; --policy.dtype=auto picks fp32 here"
        )
    if outer is not None:
        name = str(outer).removeprefix("torch.")
        log = f"SimVLA trains under the {name} autocast opened outside the policy (honoured; alone: {reason})"
        return Precision(outer, None, log, warning)
    if dtype == torch.float32:
        return Precision(dtype, None, f"SimVLA trains in float32 ({reason})", warning)
    return Precision(dtype, dtype, f"SimVLA trains under bfloat16 autocast ({reason})", warning)


class TrainingPrecision:
    """The autocast around the training loss, chosen on the device of the first batch (and again if that
    device or the outer autocast changes), with its INFO line and warning logged once per choice."""

    def __init__(self, config):
        self.config = config
        self._chosen: tuple | None = None  # ((device, outer autocast dtype), Precision)

    def autocast(self, device: torch.device):
        outer = torch.get_autocast_dtype(device.type) if torch.is_autocast_enabled(device.type) else None
        if self._chosen is None or self._chosen[0] != (device, outer):
            precision = choose_precision(self.config.dtype, probe_hardware(device), outer)
            logger.info(precision.log)
            if precision.warning:
                logger.warning(precision.warning)
            self._chosen = ((device, outer), precision)
        dtype = self._chosen[1].autocast
        return torch.autocast(device.type, dtype=dtype) if dtype else contextlib.nullcontext()


def inference_weights_bf16(asked: bool, hardware: Hardware) -> tuple[bool, str | None]:
    """`inference_bf16` by the same rule: cast the weights to bf16 only where bf16 is native; elsewhere they
    stay fp32, and the returned line says why (a checkpoint configured for a GPU stays fast on a CPU)."""
    if not asked:
        return False, None
    native, why = hardware.native_bf16()
    if native:
        return True, f"SimVLA infers with bf16 weights (inference_bf16=true; {hardware}: {why})"
    return False, (
        f"inference_bf16=true, but {hardware}: {why}, so the weights stay float32 (bf16 matmuls would be "
        "many times slower there)"
    )


def probe_hardware(device: torch.device | str) -> Hardware:
    """Read the device's name and bf16 capabilities from torch."""
    device = torch.device(device)
    if device.type == "cuda":
        index = device.index if device.index is not None else torch.cuda.current_device()
        return Hardware(
            "cuda", torch.cuda.get_device_name(index), cuda_capability=torch.cuda.get_device_capability(index)
        )
    if device.type == "cpu":
        return Hardware(
            "cpu",
            cpu_model_name(),
            cpu_isa=torch.backends.cpu.get_cpu_capability(),
            cpu_amx=torch.cpu._is_amx_tile_supported(),
            cpu_avx512_bf16=torch.cpu._is_avx512_bf16_supported(),
        )
    return Hardware(device.type, device.type)


def cpu_model_name() -> str:
    try:
        with open("/proc/cpuinfo") as info:
            return next(line.split(":", 1)[1].strip() for line in info if line.startswith("model name"))
    except (OSError, StopIteration):
        return platform.processor() or platform.machine()
