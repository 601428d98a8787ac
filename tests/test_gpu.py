"""The GPU path: which device "auto" picks, the refusal of f64 on Vulkan, the device in the summary, and tests
marked ``gpu`` that run the engine on each GPU arch at hand against the CPU backend in the same precision.

Taichi initialises once per process, so every GPU run happens in a child process (tests/gpu_check.py). A Vulkan
device counts as at hand when the loader lists one, Mesa's software device lavapipe included (CI installs
Debian's ``mesa-vulkan-drivers``: see .ci/run); CUDA when the driver names a device.
"""

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from kltaichi import backend, devices

from cli_runner import cli

ROOT = Path(__file__).resolve().parents[1]
LAVAPIPE = Path("/usr/share/vulkan/icd.d/lvp_icd.x86_64.json")
LLVMPIPE = {"name": "llvmpipe (LLVM 15.0.6, 256 bits)", "type": "cpu", "api": "1.3.230"}
DISCRETE = {"name": "NVIDIA GeForce RTX 4090", "type": "discrete-gpu", "api": "1.3.277"}


def _env(**extra) -> dict:
    env = dict(os.environ, XDG_RUNTIME_DIR=os.environ.get("XDG_RUNTIME_DIR") or "/tmp", **extra)
    env.pop("KLTAICHI_MUTATE", None)
    return env


def gpu_archs() -> list[str]:
    """The GPU archs this machine can run: CUDA where the driver names a device, Vulkan where the loader lists
    any device (a software one too)."""
    return [arch for arch, here in (("cuda", bool(devices.cuda_name())), ("vulkan", bool(devices.vulkan_devices())))
            if here]


def test_auto_passes_over_software_vulkan_devices():
    assert backend.auto_candidates("f32", (LLVMPIPE,)) == ("cuda", "metal", "cpu")
    assert backend.auto_candidates("f32", ()) == ("cuda", "metal", "cpu")
    assert backend.auto_candidates("f32", (LLVMPIPE, DISCRETE)) == ("cuda", "vulkan", "metal", "cpu")
    assert backend.auto_candidates("f64", (DISCRETE,)) == ("cuda", "metal", "cpu")  # Vulkan runs f32 only
    assert devices.is_software(LLVMPIPE) and not devices.is_software(DISCRETE)
    assert devices.is_software({"name": "SwiftShader Device (Subzero)", "type": "other"})
    assert devices.is_software({"name": "Some GPU", "type": "cpu"})
    assert devices.vulkan_device_in_use([LLVMPIPE, DISCRETE]) == DISCRETE
    assert devices.vulkan_device_in_use([LLVMPIPE]) == LLVMPIPE and devices.vulkan_device_in_use([]) is None


def test_vulkan_f64_is_refused_in_one_line(tmp_path):
    with pytest.raises(backend.BackendError) as err:
        backend.init("vulkan", "f64")
    assert str(err.value) == backend.VULKAN_F64 and "'f32'" in str(err.value) and "\n" not in str(err.value)
    res = cli("run", "thesis_5_2_1_multi", "--out", tmp_path / "run", "--arch", "vulkan", "--t-end", "1")
    assert res.returncode == 2 and len(res.stderr.strip().splitlines()) == 1
    assert "--arch vulkan --precision f64" in res.stderr and "--precision f32" in res.stderr
    assert not (tmp_path / "run").exists()


@pytest.mark.skipif(not LAVAPIPE.exists(), reason="no lavapipe (Debian's mesa-vulkan-drivers) on this machine")
def test_lavapipe_is_listed_and_auto_takes_the_cpu_over_it():
    env = _env(VK_ICD_FILENAMES=str(LAVAPIPE))
    listed = json.loads(subprocess.run([sys.executable, devices.__file__], capture_output=True, text=True, env=env,
                                       check=True).stdout)
    assert len(listed) == 1 and listed[0]["type"] == "cpu" and "llvmpipe" in listed[0]["name"]
    code = "import kltaichi, kltaichi.backend as b; print(kltaichi.init('auto', 'f32'), b.current().device)"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=env, check=True).stdout
    expected = "cuda" if devices.cuda_name() else "cpu"
    assert out.split()[0] == expected and out.split(maxsplit=1)[1].strip() == backend._device_name(expected)


def _check(arch: str, precision: str, path: Path, what: str) -> dict:
    res = subprocess.run([sys.executable, ROOT / "tests" / "gpu_check.py", arch, precision, path, what],
                         capture_output=True, text=True, env=_env(), timeout=600)
    assert res.returncode == 0, res.stderr[-2000:]
    return dict(np.load(path))


@pytest.mark.gpu
@pytest.mark.parametrize("arch", gpu_archs() or [pytest.param("none", marks=pytest.mark.skip(
    reason="no GPU backend on this machine (no CUDA device, no Vulkan device: install mesa-vulkan-drivers for "
           "lavapipe)"))])
def test_labels_on_the_gpu_equal_the_cpus(arch, tmp_path):
    """Both labelling methods on few, many and clustered agents and on exact ties (tests/gpu_check.py): the label
    images equal the CPU backend's in the same precision (f32, which every GPU backend runs), pixel for pixel."""
    cpu = _check("cpu", "f32", tmp_path / "cpu.npz", "labels")
    gpu = _check(arch, "f32", tmp_path / "gpu.npz", "labels")
    assert str(gpu.pop("arch")) == arch and str(cpu.pop("arch")) == "cpu"
    assert sorted(gpu) == sorted(cpu) and len(cpu) == 8
    for key in cpu:
        assert np.array_equal(gpu[key], cpu[key]), f"{key}: {np.count_nonzero(gpu[key] != cpu[key])} pixels differ"
