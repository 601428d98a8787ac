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


@pytest.mark.gpu
@pytest.mark.parametrize("arch", GPU_ARCHS)
def test_labels_on_the_gpu_equal_the_cpus(arch, tmp_path):
    """Both labelling methods on few, many and clustered agents and on exact ties (tests/gpu_check.py): the label
    images equal the CPU backend's in the same precision (f32, which every GPU backend runs), pixel for pixel."""
    cpu = _check("cpu", "f32", tmp_path / "cpu.npz", "labels")
    gpu = _check(arch, "f32", tmp_path / "gpu.npz", "labels")
    assert str(gpu.pop("arch")) == arch and str(cpu.pop("arch")) == "cpu"
    assert sorted(gpu) == sorted(cpu) and len(cpu) == 8
    for key in cpu:
        assert np.array_equal(gpu[key], cpu[key]), f"{key}: {np.count_nonzero(gpu[key] != cpu[key])} pixels differ"


def _worst(a: np.ndarray, ref: np.ndarray, floor: float = 1e-9) -> float:
    """Largest relative difference per cell, over the cells holding more than ``floor`` of the total."""
    ok = ref > floor * ref.sum()
    return float((np.abs(a - ref)[ok] / ref[ok]).max())


@pytest.mark.gpu
@pytest.mark.parametrize("arch", GPU_ARCHS)
def test_integrals_on_the_gpu_agree_with_the_cpus(arch, tmp_path):
    """Both rules and both labelling methods on the layouts of tests/gpu_check.py, in f32 on the GPU: the same
    labels as the CPU's f32 run, no mass lost, and per cell (mass, H_i, Ḣ_i) within the f32 error the CPU backend
    itself shows against its f64 run. Measured on lavapipe, largest relative error of a cell's mass: the sub-pixel
    rule 1e-6–4.1e-5 on the CPU in f32 against f64, and 1.8e-7–1.7e-6 on the GPU against the CPU in f32; the
    midpoint rule 1.4e-5–6.8e-5 on the CPU in f32 (its row recurrence, restarted every CHUNK = 64 pixels) and
    1.9e-7–4e-7 on the GPU against f64 (restarted every GPU_CHUNK = 4 pixels, since the GPU's exp() is less
    accurate: kltaichi.cells.reduce). Bounds: the sub-pixel rule's GPU masses within 1e-5 of the CPU's f32 ones,
    masses and H_i within 1.5× the CPU's f32 error (+1e-6) of f64; the midpoint rule's within max(the CPU's f32
    error, 1e-5) of f64; the total mass within 5e-6 of f64 (the GPU path lost 3.9–100% of it before)."""
    import gpu_check

    gpu_check.main("cpu", "f64", tmp_path / "f64.npz", "integrals")
    f64 = dict(np.load(tmp_path / "f64.npz"))
    cpu = _check("cpu", "f32", tmp_path / "cpu.npz", "integrals")
    gpu = _check(arch, "f32", tmp_path / "gpu.npz", "integrals")
    assert str(gpu.pop("arch")) == arch and str(cpu.pop("arch")) == "cpu"
    masses = [k for k in cpu if k.endswith("-mass")]
    assert len(masses) == 16
    for key in masses:
        case = key[:-len("-mass")]
        assert np.array_equal(gpu[case + "-labels"], cpu[case + "-labels"]), case
        assert abs(gpu[key].sum() - f64[key].sum()) <= 5e-6, (case, gpu[key].sum(), f64[key].sum())
        for field in ("mass", "coverage"):
            k = f"{case}-{field}"
            own = _worst(cpu[k], f64[k])
            if "subpixel" in case:
                if field == "mass":
                    assert _worst(gpu[k], cpu[k]) <= 1e-5, (k, _worst(gpu[k], cpu[k]))
                assert _worst(gpu[k], f64[k]) <= 1.5 * own + 1e-6, (k, _worst(gpu[k], f64[k]), own)
            else:
                assert _worst(gpu[k], f64[k]) <= max(own, 1e-5), (k, _worst(gpu[k], f64[k]), own)
        rate = f"{case}-coverage_rate"  # Ḣ_i changes sign: relative to the largest |Ḣ_i|
        scale = np.abs(f64[rate]).max()
        own = np.abs(cpu[rate] - f64[rate]).max() / scale
        assert np.abs(gpu[rate] - f64[rate]).max() / scale <= 1.5 * max(own, 1e-5), (rate, own)


@pytest.mark.gpu
@pytest.mark.parametrize("arch", GPU_ARCHS)
def test_a_thesis_run_on_the_gpu_follows_the_cpus(arch, tmp_path):
    """`kltaichi run thesis_5_2_1_multi` (150², 50 steps of the 750) in f32 on the GPU and on the CPU: the same
    trajectory to f32 rounding grown over the run, and H, D within 1e-4 relative at the end."""
    import h5py

    def run(on):
        out = tmp_path / on
        res = subprocess.run([Path(sys.executable).with_name("kltaichi"), "run", "thesis_5_2_1_multi", "--out", out,
                              "--arch", on, "--precision", "f32", "--resolution", "150", "--t-end", "10",
                              "--no-video", "--no-figures"], capture_output=True, text=True, env=_env(), cwd=tmp_path,
                             timeout=600)
        assert res.returncode == 0, res.stderr[-2000:]
        summary = json.loads((out / "summary.json").read_text())
        with h5py.File(out / "trajectory.h5") as f:
            return summary, f["positions"][...], f["H"][...]

    (s_cpu, p_cpu, h_cpu), (s_gpu, p_gpu, h_gpu) = run("cpu"), run(arch)
    assert s_gpu["arch"] == arch and s_gpu["precision"] == "f32" and s_gpu["device"]
    assert s_gpu["steps"] == s_cpu["steps"] == 50 and p_gpu.shape == p_cpu.shape
    assert np.abs(p_gpu - p_cpu).max() < 1e-3  # positions ~ 10–140: f32 rounding (6e-6 relative) grown over 50 steps
    assert np.abs(h_gpu - h_cpu).max() <= 1e-4 * np.abs(h_cpu).max()
    assert s_gpu["D"] == pytest.approx(s_cpu["D"], rel=1e-3)



@pytest.mark.gpu
@pytest.mark.parametrize("arch", GPU_ARCHS)
def test_f64_on_the_gpu_agrees_with_the_cpu_to_rounding(arch, tmp_path):
    """f64 on the GPU (on Vulkan with kltaichi.cells.common's exp64 in place of the 32-bit-only exp()): the row
    sweep's labels and both rules' cells against the CPU backend's f64 run. Measured on lavapipe: masses within
    4.8e-14 relative, H_i within 8e-14 but for one cell of the clustered layout (1.8e-12), Ḣ_i within 4e-13 of
    the largest |Ḣ_i|: the order of the sums and exp64's 1-ulp errors. Bounds 1e-12, 5e-12 and 1e-12."""
    import gpu_check

    gpu_check.main("cpu", "f64", tmp_path / "cpu.npz", "integrals", "brute")
    cpu = dict(np.load(tmp_path / "cpu.npz"))
    gpu = _check(arch, "f64", tmp_path / "gpu.npz", "integrals", "brute")
    assert str(gpu.pop("arch")) == arch and str(cpu.pop("arch")) == "cpu" and sorted(gpu) == sorted(cpu)
    for key in cpu:
        if key.endswith("-labels"):
            assert np.array_equal(gpu[key], cpu[key]), key
        elif key.endswith("-coverage_rate"):
            assert np.abs(gpu[key] - cpu[key]).max() <= 1e-12 * np.abs(cpu[key]).max(), key
        else:
            assert _worst(gpu[key], cpu[key]) <= (1e-12 if key.endswith("-mass") else 5e-12), (key, _worst(gpu[key],
                                                                                                          cpu[key]))


@pytest.mark.gpu
@pytest.mark.parametrize("arch", [a for a in GPU_ARCHS if a == "vulkan"] or [pytest.param(
    "none", marks=pytest.mark.skip(reason="no Vulkan device on this machine (install mesa-vulkan-drivers for "
                                          "lavapipe)"))])
def test_exp64_on_vulkan_is_within_one_ulp_of_numpy(arch, tmp_path):
    """kltaichi.cells.common's exp64 on the device, against NumPy's exp (correctly rounded to within 1 ulp):
    every normal result within 1 ulp (measured: 1), counted as the distance of the two doubles' bit patterns.
    Results below 2⁻¹⁰²² come back 0 on lavapipe, which does not keep f64 subnormals
    (shaderDenormPreserveFloat64 false); the engine never needs them (φ_d is restarted from exp() below 1e-280)."""
    import gpu_check

    gpu = _check(arch, "f64", tmp_path / "exp.npz", "exp64")
    z, values = gpu["z"], gpu["exp"]
    assert np.array_equal(z, gpu_check.exp_points())
    ref = np.exp(z)
    normal = ref >= np.finfo(np.float64).tiny
    assert normal.sum() > 190000
    ulps = np.abs(values[normal].view(np.int64) - ref[normal].view(np.int64))
    assert ulps.max() <= 1, (ulps.max(), z[normal][np.argmax(ulps)])
    assert np.all(values[~normal] <= ref[~normal] + 5e-324) and np.all(values >= 0)
