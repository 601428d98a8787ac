"""Which devices a backend would run on: the Vulkan physical devices the loader lists, CUDA's first device, the CPU.

kltaichi asks before it initialises Taichi, so that ``arch="auto"`` can pass over a Vulkan device that is a
software renderer on the CPU (Mesa's lavapipe, whose device is named "llvmpipe", or SwiftShader): on a machine
with Mesa installed and no GPU, that is the only Vulkan device, and it runs the kernels slower than the CPU
backend. ``summary.json`` records the device's name beside the arch.

The Vulkan query runs in a child process (this file as a script, standard library only): a broken driver can
crash the process that loads it, and the child's crash only means "no usable Vulkan device".
"""

from __future__ import annotations

import ctypes
import ctypes.util
import functools
import json
import os
import platform
import subprocess
import sys

#: VkPhysicalDeviceType values, by name.
DEVICE_TYPES = {0: "other", 1: "integrated-gpu", 2: "discrete-gpu", 3: "virtual-gpu", 4: "cpu"}
#: Substrings of the names of Vulkan devices that render in software on the CPU.
SOFTWARE_NAMES = ("llvmpipe", "lavapipe", "swiftshader")


def is_software(device: dict) -> bool:
    """Whether a Vulkan device (as :func:`vulkan_devices` lists it) renders in software on the CPU."""
    return device.get("type") == "cpu" or any(s in device.get("name", "").lower() for s in SOFTWARE_NAMES)


def _query_vulkan() -> list[dict]:
    """The physical devices of a Vulkan instance, [{"name", "type", "api"}], in the loader's order (raises
    OSError or RuntimeError where there is no loader or no instance)."""
    lib = ctypes.CDLL(ctypes.util.find_library("vulkan") or "libvulkan.so.1")

    class AppInfo(ctypes.Structure):
        _fields_ = [("sType", ctypes.c_int), ("pNext", ctypes.c_void_p), ("pApplicationName", ctypes.c_char_p),
                    ("applicationVersion", ctypes.c_uint32), ("pEngineName", ctypes.c_char_p),
                    ("engineVersion", ctypes.c_uint32), ("apiVersion", ctypes.c_uint32)]

    class CreateInfo(ctypes.Structure):
        _fields_ = [("sType", ctypes.c_int), ("pNext", ctypes.c_void_p), ("flags", ctypes.c_uint32),
                    ("pApplicationInfo", ctypes.POINTER(AppInfo)), ("enabledLayerCount", ctypes.c_uint32),
                    ("ppEnabledLayerNames", ctypes.c_void_p), ("enabledExtensionCount", ctypes.c_uint32),
                    ("ppEnabledExtensionNames", ctypes.c_void_p)]

    app = AppInfo(0, None, b"kltaichi", 1, b"kltaichi", 1, (1 << 22))  # VK_STRUCTURE_TYPE_APPLICATION_INFO, 1.0
    info = CreateInfo(1, None, 0, ctypes.pointer(app), 0, None, 0, None)  # VK_STRUCTURE_TYPE_INSTANCE_CREATE_INFO
    instance = ctypes.c_void_p()
    if lib.vkCreateInstance(ctypes.byref(info), None, ctypes.byref(instance)) != 0:
        raise RuntimeError("vkCreateInstance failed")
    try:
        count = ctypes.c_uint32(0)
        lib.vkEnumeratePhysicalDevices(instance, ctypes.byref(count), None)
        handles = (ctypes.c_void_p * count.value)()
        lib.vkEnumeratePhysicalDevices(instance, ctypes.byref(count), handles)
        devices = []
        for handle in handles[:count.value]:
            # VkPhysicalDeviceProperties: apiVersion, driverVersion, vendorID, deviceID (uint32 each), deviceType
            # (int32), deviceName (char[256]), then the UUID, limits and sparse properties (under 1 KiB in all)
            props = ctypes.create_string_buffer(4096)
            lib.vkGetPhysicalDeviceProperties(ctypes.c_void_p(handle), props)
            api, kind = int.from_bytes(props.raw[0:4], "little"), int.from_bytes(props.raw[16:20], "little")
            name = props.raw[20:276].split(b"\0", 1)[0].decode("utf-8", "replace")
            devices.append({"name": name, "type": DEVICE_TYPES.get(kind, "other"),
                            "api": f"{api >> 22}.{(api >> 12) & 0x3FF}.{api & 0xFFF}"})
        return devices
    finally:
        lib.vkDestroyInstance(instance, None)


@functools.lru_cache(maxsize=1)
def vulkan_devices(timeout: float = 20.0) -> tuple[dict, ...]:
    """The Vulkan physical devices on this machine, as the loader lists them (empty where there is no loader, no
    driver, or the query fails)."""
    try:
        done = subprocess.run([sys.executable, os.path.abspath(__file__)], capture_output=True, text=True,
                              timeout=timeout, env=dict(os.environ, PYTHONWARNINGS="ignore"))
        return tuple(json.loads(done.stdout)) if done.returncode == 0 else ()
    except (OSError, subprocess.SubprocessError, ValueError):
        return ()


def vulkan_device_in_use(devices) -> dict | None:
    """The device Taichi's Vulkan backend takes from ``devices``: the one TI_VISIBLE_DEVICE names, else the first
    discrete GPU, else the first device."""
    devices = list(devices)
    if not devices:
        return None
    visible = os.environ.get("TI_VISIBLE_DEVICE", "")
    if visible.isdigit() and int(visible) < len(devices):
        return devices[int(visible)]
    return next((d for d in devices if d["type"] == "discrete-gpu"), devices[0])


def cpu_name() -> str:
    """The CPU's model name (from /proc/cpuinfo on Linux), else what the platform reports."""
    try:
        with open("/proc/cpuinfo", encoding="utf-8", errors="replace") as f:
            for line in f:
                if line.lower().startswith("model name"):
                    return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or platform.machine()


def cuda_name() -> str:
    """The name of CUDA's first visible device (from the driver library), or "" where it cannot be read."""
    try:
        lib = ctypes.CDLL(ctypes.util.find_library("cuda") or "libcuda.so.1")
        device, name = ctypes.c_int(), ctypes.create_string_buffer(256)
        if lib.cuInit(0) or lib.cuDeviceGet(ctypes.byref(device), 0) or lib.cuDeviceGetName(name, 256, device):
            return ""
        return name.value.decode("utf-8", "replace")
    except (OSError, AttributeError):
        return ""


if __name__ == "__main__":  # the child process of vulkan_devices
    try:
        print(json.dumps(_query_vulkan()))
    except (OSError, RuntimeError, AttributeError):
        print("[]")
