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


GPU_ARCHS = gpu_archs() or [pytest.param("none", marks=pytest.mark.skip(
    reason="no GPU backend on this machine (no CUDA device, no Vulkan device: install mesa-vulkan-drivers for "
           "lavapipe)"))]

def test_auto_passes_over_software_vulkan_devices():
    assert backend.auto_candidates("f32", (LLVMPIPE,)) == ("cuda", "metal", "cpu")
    assert backend.auto_candidates("f32", ()) == ("cuda", "metal", "cpu")
    assert backend.auto_candidates("f32", (LLVMPIPE, DISCRETE)) == ("cuda", "vulkan", "metal", "cpu")
    assert backend.auto_candidates("f64", (DISCRETE,)) == ("cuda", "vulkan", "metal", "cpu")  # if it runs f64
    assert devices.is_software(LLVMPIPE) and not devices.is_software(DISCRETE)
    assert devices.is_software({"name": "SwiftShader Device (Subzero)", "type": "other"})
    assert devices.is_software({"name": "Some GPU", "type": "cpu"})
    assert devices.vulkan_device_in_use([LLVMPIPE, DISCRETE]) == DISCRETE
    assert devices.vulkan_device_in_use([LLVMPIPE]) == LLVMPIPE and devices.vulkan_device_in_use([]) is None


def test_f64_on_a_vulkan_device_without_it_is_refused_in_one_line(tmp_path, monkeypatch):
    """Where the device cannot run the f64 kernels (backend._vulkan_f64_works: a probe kernel), init refuses in
    one line naming f32 and the other archs, and `kltaichi run --arch vulkan` exits 2 with one line."""
    assert "'f32'" in backend.VULKAN_F64 and "'cpu'" in backend.VULKAN_F64 and "\n" not in backend.VULKAN_F64

    def refuse(arch="cpu", precision="f64", threads=None):
        raise backend.BackendError(backend.VULKAN_F64)

    monkeypatch.setattr(backend, "init", refuse)
    res = cli("run", "thesis_5_2_1_multi", "--out", tmp_path / "run", "--arch", "vulkan", "--t-end", "1")
    assert res.returncode == 2 and len(res.stderr.strip().splitlines()) == 1
    assert "--arch vulkan --precision f64" in res.stderr and "--precision f32" in res.stderr
    assert not (tmp_path / "run").exists()
    if devices.vulkan_devices():  # the real refusal, with the probe failing, in a process of its own
        code = ("import kltaichi.backend as b\nb._vulkan_f64_works = lambda ti: False\ntry:\n    b.init('vulkan', "
                "'f64')\nexcept b.BackendError as e:\n    print(e)\nelse:\n    print('initialised')")
        out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=_env(), check=True)
        assert out.stdout.strip() == backend.VULKAN_F64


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


def _check(arch: str, precision: str, path: Path, what: str, *more: str) -> dict:
    res = subprocess.run([sys.executable, ROOT / "tests" / "gpu_check.py", arch, precision, path, what, *more],
                         capture_output=True, text=True, env=_env(), timeout=600)
    assert res.returncode == 0, res.stderr[-2000:]
    return dict(np.load(path))


_RUNS: dict = {}


def _results(arch: str, precision: str, tmp_path_factory) -> dict:
    """tests/gpu_check.py's results on ``arch`` in ``precision``, one process per pair in this test session (its
    pytest-xdist workers share them through a locked file): on a GPU everything (f32: labels by both methods, the
    row sweep's integrals, a thesis run; f64: the integrals and exp64), on the CPU in f32 the labels (the f64
    references come from this process)."""
    import fcntl

    key = (arch, precision)
    if key not in _RUNS:
        what = {"cpu": "labels", "f32": "labels+integrals+run", "f64": "integrals+exp64"}
        mode = what["cpu"] if arch == "cpu" else what[precision]
        shared = tmp_path_factory.getbasetemp()
        shared = shared.parent if os.environ.get("PYTEST_XDIST_WORKER") else shared
        path = shared / f"gpu-check-{arch}-{precision}.npz"
        with open(shared / f"gpu-check-{arch}-{precision}.lock", "w") as lock:
            fcntl.flock(lock, fcntl.LOCK_EX)  # the first worker runs it, the others wait and read its file
            if not path.exists():
                _check(arch, precision, path.with_suffix(".part.npz"), mode,
                       "brute,jfa" if "labels" in mode else "brute")
                path.with_suffix(".part.npz").rename(path)
        _RUNS[key] = dict(np.load(path))
        assert str(_RUNS[key]["arch"]) == arch
    return _RUNS[key]


@pytest.fixture(scope="module")
def f64_reference(tmp_path_factory):
    """The CPU f64 integrals of gpu_check's layouts (row sweep), computed in this process, and a thesis run."""
    import gpu_check

    path = tmp_path_factory.mktemp("cpu-f64") / "results.npz"
    gpu_check.main("cpu", "f64", path, "integrals+run", "brute")
    return dict(np.load(path))


def _worst(a: np.ndarray, ref: np.ndarray, floor: float = 1e-9) -> float:
    """Largest relative difference per cell, over the cells holding more than ``floor`` of the total."""
    ok = ref > floor * ref.sum()
    return float((np.abs(a - ref)[ok] / ref[ok]).max())


#: The f32 error the CPU backend shows against its f64 run on gpu_check's layouts (row sweep), measured, the largest
#: over the layouts: the relative difference of a cell's mass and H_i (cells above 1e-9 of the total; an H_i of a
#: small cell loses digits to cancellation), and of Ḣ_i relative to the largest |Ḣ_i|.
CPU_F32_ERROR = {("subpixel", "mass"): 5.05e-5, ("subpixel", "coverage"): 2.41e-3,
                 ("subpixel", "coverage_rate"): 2.82e-5, ("midpoint", "mass"): 6.79e-5,
                 ("midpoint", "coverage"): 6.56e-5, ("midpoint", "coverage_rate"): 2.93e-5}


@pytest.mark.gpu
@pytest.mark.parametrize("arch", GPU_ARCHS)
def test_labels_on_the_gpu_equal_the_cpus(arch, tmp_path_factory):
    """Both labelling methods on few, many and clustered agents and on exact ties (tests/gpu_check.py): the label
    images equal the CPU backend's in the same precision (f32, which every GPU backend runs), pixel for pixel."""
    cpu, gpu = _results("cpu", "f32", tmp_path_factory), _results(arch, "f32", tmp_path_factory)
    keys = [k for k in cpu if k != "arch"]
    assert len(keys) == 10
    for key in keys:
        assert np.array_equal(gpu[key], cpu[key]), f"{key}: {np.count_nonzero(gpu[key] != cpu[key])} pixels differ"


@pytest.mark.gpu
@pytest.mark.parametrize("arch", GPU_ARCHS)
def test_integrals_on_the_gpu_agree_with_the_cpus(arch, tmp_path_factory, f64_reference):
    """Both rules on the layouts of tests/gpu_check.py and a Gaussian mixture, the sub-pixel rule for an image target
    and with obstacles, in f32 on the GPU, against the CPU's f64 run: the f64 labels (no tie among these layouts
    is closer than f32 can tell), no mass lost, and per cell within 2× the f32 error the CPU backend itself
    shows against f64 (CPU_F32_ERROR). Measured on lavapipe, case by case against the CPU's own f32 error: the
    sub-pixel rule 0.5–2.4× (masses 0.5–1.03×), the midpoint rule 0.01–1.3× (its row recurrence restarts from
    exp() every 64 pixels on the CPU, every 4 on a GPU, whose exp() is less accurate: kltaichi.cells.reduce).
    The total mass within 5e-6 of f64 (the GPU path lost 3.9–100% of it before)."""
    gpu, f64 = _results(arch, "f32", tmp_path_factory), f64_reference
    masses = [k for k in gpu if k.endswith("-mass")]
    assert len(masses) == 14  # 5 layouts and a mixture by both rules; an image and obstacles by the sub-pixel rule
    for key in masses:
        case = key[:-len("-mass")]
        rule = "subpixel" if "subpixel" in case else "midpoint"
        assert np.array_equal(gpu[case + "-labels"], f64[case + "-labels"]), case
        assert abs(gpu[key].sum() - f64[key].sum()) <= 5e-6, (case, gpu[key].sum(), f64[key].sum())
        for field in ("mass", "coverage"):
            k = f"{case}-{field}"
            assert _worst(gpu[k], f64[k]) <= 2 * CPU_F32_ERROR[rule, field], (k, _worst(gpu[k], f64[k]))
        rate = f"{case}-coverage_rate"  # Ḣ_i changes sign: relative to the largest |Ḣ_i|
        error = np.abs(gpu[rate] - f64[rate]).max() / np.abs(f64[rate]).max()
        assert error <= 2 * CPU_F32_ERROR[rule, "coverage_rate"], (rate, error)


@pytest.mark.gpu
@pytest.mark.parametrize("arch", GPU_ARCHS)
def test_a_thesis_run_on_the_gpu_follows_the_cpus(arch, tmp_path_factory, f64_reference):
    """thesis_5_2_1_multi at 150², its first 25 steps, in f32 on the GPU against the CPU's f64 run: the same
    trajectory to f32 rounding grown over the run, and H, D within 1e-4 relative."""
    gpu, f64 = _results(arch, "f32", tmp_path_factory), f64_reference
    assert gpu["run_positions"].shape == f64["run_positions"].shape == (26, 8, 2)
    assert np.abs(gpu["run_positions"] - f64["run_positions"]).max() < 1e-3  # positions 10–140, f32: 6e-8 relative
    assert np.abs(gpu["run_H"] - f64["run_H"]).max() <= 1e-4 * np.abs(f64["run_H"]).max()
    assert np.abs(gpu["run_D"] - f64["run_D"]).max() <= 1e-4 * np.abs(f64["run_D"]).max()


@pytest.mark.gpu
@pytest.mark.parametrize("arch", GPU_ARCHS)
def test_f64_on_the_gpu_agrees_with_the_cpu_to_rounding(arch, tmp_path_factory, f64_reference):
    """f64 on the GPU (on Vulkan with kltaichi.cells.common's exp64 in place of the 32-bit-only exp()): the row
    sweep's labels and both rules' cells against the CPU backend's f64 run. Measured on lavapipe: masses within
    4.8e-14 relative, H_i within 8e-14 but for one cell of the clustered layout (1.8e-12), Ḣ_i within 4e-13 of
    the largest |Ḣ_i|: the order of the sums and exp64's 1-ulp errors. Bounds 1e-12, 5e-12 and 1e-12."""
    gpu, cpu = _results(arch, "f64", tmp_path_factory), f64_reference
    keys = [k for k in gpu if not k.startswith("exp") and k != "arch"]
    assert len(keys) == 48
    for key in keys:
        if key.endswith("-labels"):
            assert np.array_equal(gpu[key], cpu[key]), key
        elif key.endswith("-coverage_rate"):
            assert np.abs(gpu[key] - cpu[key]).max() <= 1e-12 * np.abs(cpu[key]).max(), key
        else:
            bound = 1e-12 if key.endswith("-mass") else 5e-12
            assert _worst(gpu[key], cpu[key]) <= bound, (key, _worst(gpu[key], cpu[key]))


@pytest.mark.gpu
@pytest.mark.parametrize("arch", [a for a in GPU_ARCHS if a == "vulkan"] or [pytest.param(
    "none", marks=pytest.mark.skip(reason="no Vulkan device on this machine (install mesa-vulkan-drivers for "
                                          "lavapipe)"))])
def test_exp64_on_vulkan_is_within_one_ulp_of_numpy(arch, tmp_path_factory):
    """kltaichi.cells.common's exp64 on the device, against NumPy's exp: every normal result within 1 ulp
    (measured: 1), counted as the distance of the two doubles' bit patterns. Results below 2⁻¹⁰²² come back 0
    on lavapipe, which does not keep f64 subnormals (shaderDenormPreserveFloat64 false); the engine never needs
    them (φ_d is restarted from exp() below 1e-280)."""
    import gpu_check

    gpu = _results(arch, "f64", tmp_path_factory)
    z, values = gpu["exp_z"], gpu["exp"]
    assert np.array_equal(z, gpu_check.exp_points())
    ref = np.exp(z)
    normal = ref >= np.finfo(np.float64).tiny
    assert normal.sum() > 190000
    ulps = np.abs(values[normal].view(np.int64) - ref[normal].view(np.int64))
    assert ulps.max() <= 1, (ulps.max(), z[normal][np.argmax(ulps)])
    assert np.all(values[~normal] <= ref[~normal] + 5e-324) and np.all(values >= 0)
