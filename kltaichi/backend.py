"""The one place that initialises Taichi.

Taichi is never initialised at import time: :func:`init` is called explicitly (or lazily, with the
defaults, by the first engine that needs it). ``ti.gpu`` is never used, because on a headless machine
without a GPU driver it can crash instead of falling back; ``"auto"`` tries an explicit list of GPU
backends and falls back to the CPU, and the arch really in use is reported.
"""

from __future__ import annotations

import contextlib
import io
import os
import weakref
from dataclasses import dataclass

import numpy as np

from . import devices

ARCHS = ("cpu", "cuda", "vulkan", "metal", "auto")
PRECISIONS = ("f64", "f32")
#: Invocations per workgroup on a software Vulkan device (see _try_init).
SOFTWARE_VULKAN_BLOCK_DIM = 8
#: GPU backends tried by ``arch="auto"``, in this order, before the CPU.
AUTO_ORDER = ("cuda", "vulkan", "metal")


class BackendError(RuntimeError):
    """The requested Taichi backend or precision cannot be used."""


@dataclass(frozen=True)
class Backend:
    """What :func:`init` settled on: the arch name really running, the float precision and the device's name."""

    arch: str
    precision: str
    device: str = ""

    @property
    def real(self):
        import taichi as ti

        return ti.f64 if self.precision == "f64" else ti.f32

    @property
    def numpy_real(self):
        import numpy as np

        return np.float64 if self.precision == "f64" else np.float32


_current: Backend | None = None


def _memoise_function_sources() -> None:
    """Read each Taichi function's source once per process instead of once per call site.

    Taichi 1.7 transforms a ``ti.func`` anew at every call site, and each time it looks the function's
    source up again (``inspect.getsourcelines``, which re-tokenises the file around it), re-wraps every line
    and parses it: about 1.3 ms per call site, 0.14 s of a process's first sub-pixel ``integrate()`` (110
    call sites). The source text of a function object does not change, so it is kept per function; the
    tree is still parsed afresh for every call site (the transform annotates it), and the rest is
    Taichi's own code. Skipped (and harmless) if this Taichi has another layout.
    """
    try:
        from taichi.lang import kernel_impl
    except ImportError:  # pragma: no cover - another Taichi layout
        return
    original = getattr(kernel_impl, "_get_tree_and_ctx", None)
    needed = ("getsourcefile", "getsourcelines", "textwrap", "ast", "_get_global_vars", "ASTTransformerContext")
    if original is None or getattr(original, "_kltaichi_memoised", False) or not all(
            hasattr(kernel_impl, name) for name in needed):
        return
    sources = weakref.WeakKeyDictionary()  # a function's entry goes with it

    def _get_tree_and_ctx(self, excluded_parameters=(), is_kernel=True, arg_features=None, args=None,
                          ast_builder=None, is_real_function=False):
        entry = sources.get(self.func)
        if entry is None:
            file = kernel_impl.getsourcefile(self.func)
            src, start_lineno = kernel_impl.getsourcelines(self.func)
            src = [kernel_impl.textwrap.fill(line, tabsize=4, width=9999) for line in src]
            entry = sources[self.func] = (file, src, start_lineno, kernel_impl.textwrap.dedent("\n".join(src)))
        file, src, start_lineno, text = entry
        tree = kernel_impl.ast.parse(text)
        tree.body[0].decorator_list = []
        global_vars = kernel_impl._get_global_vars(self.func)
        if is_kernel or is_real_function:  # inject template parameters into globals (as Taichi does)
            for i in self.template_slot_locations:
                global_vars[self.arguments[i].name] = args[i]
        return tree, kernel_impl.ASTTransformerContext(
            excluded_parameters=excluded_parameters, is_kernel=is_kernel, func=self, arg_features=arg_features,
            global_vars=global_vars, argument_data=args, src=list(src), start_lineno=start_lineno, file=file,
            ast_builder=ast_builder, is_real_function=is_real_function)

    _get_tree_and_ctx._kltaichi_memoised = True
    kernel_impl._get_tree_and_ctx = _get_tree_and_ctx


def _arch_name(ti_arch) -> str:
    name = str(ti_arch).split(".")[-1]
    return {"x64": "cpu", "arm64": "cpu"}.get(name, name)


def _memoise_source_positions() -> None:
    """Cheapen the source-position text that Taichi's frontend formats for every AST node it compiles.

    Taichi 1.7 builds a caret-annotated source excerpt (with ``textwrap``) for each statement and
    expression of a kernel, on every compilation, even when nothing fails. A ``ti.func`` is
    re-transformed at each call site, so the same excerpts are formatted again and again: that was
    about 60% of the sub-pixel kernels' first-call build. The text depends only on the node's place in
    its source, so it is memoised by that place, and it is Taichi's own first line (file, line,
    function) and the source line, without the wrapped caret lines (another ~10% of a process's first
    call). Skipped (and harmless) if this Taichi has no such method.
    """
    try:
        from taichi.lang.ast.ast_transformer_utils import ASTTransformerContext
    except ImportError:  # pragma: no cover - another Taichi layout
        return
    original = getattr(ASTTransformerContext, "get_pos_info", None)
    if original is None or getattr(original, "_kltaichi_memoised", False):
        return
    cache: dict = {}

    def get_pos_info(self, node):
        body = getattr(node, "body", None)
        key = (self.file, self.lineno_offset, self.indent, getattr(self.func, "func", self.func).__name__,
               type(node).__name__, node.lineno, node.end_lineno, node.col_offset, node.end_col_offset,
               body[0].lineno if isinstance(body, list) and body else None)
        text = cache.get(key)
        if text is None:
            try:
                line = self.src[node.lineno - 1].rstrip()
                text = (f'File "{self.file}", line {node.lineno + self.lineno_offset}, in '
                        f"{self.func.func.__name__}:\n{line}\n")
            except (AttributeError, IndexError, TypeError):  # another layout of the context: Taichi's own text
                text = original(self, node)
            cache[key] = text
        return text

    get_pos_info._kltaichi_memoised = True
    ASTTransformerContext.get_pos_info = get_pos_info


def _own_cache(name: str) -> dict:
    """The ti.init setting that puts kernels built with settings the offline cache does not key on in a
    directory ``name`` of their own inside Taichi's cache (nothing where the user chose the cache's place)."""
    if os.environ.get("TI_OFFLINE_CACHE_FILE_PATH"):
        return {}
    from taichi.lang import impl

    return {"offline_cache_file_path": os.path.join(impl.default_cfg().offline_cache_file_path, name)}


def _try_init(ti, arch_name: str, precision: str, threads: int | None = None) -> str | None:
    """Initialise on one arch without fallback; return the arch name in use or None if unavailable."""
    real = ti.f64 if precision == "f64" else ti.f32
    target = ti.cpu if arch_name == "cpu" else getattr(ti, arch_name)
    extra = {"cpu_max_num_threads": int(threads)} if threads else {}
    if arch_name == "cpu":
        # Taichi's default CPU pass splits each parallel loop into one contiguous chunk per thread, at least
        # 512 iterations each: a loop over 128 blocks of rows then ran in one thread, and a loop over rows got
        # one static half per thread however unequal their cost. Without it the loop's iterations go to the
        # pool in tasks of loop_config's block_dim (or Taichi's adaptive default), taken as threads free up.
        extra["make_cpu_multithreading_loop"] = False
        # Taichi's control-flow-graph passes (store-to-load forwarding, dead-store elimination over the whole
        # kernel) took most of a reduction kernel's build: 13-18 s against 3.5-7.5 s without them, one such kernel
        # per target kind, loop variant and rule. LLVM's own optimisation runs either way: ms per call unchanged
        # within this machine's noise (8 to 10^4 agents, 600² to 2048²); the thesis's, the image's and the
        # obstacles' runs bit for bit the same, the pooled and block loops' sums equal to rounding (positions
        # 1e-11 to 6e-9 apart after 12 steps of 300 and 1200 agents). The offline cache keys on the setting.
        extra["cfg_optimization"] = False
        # Taichi's offline cache does not key its kernels on make_cpu_multithreading_loop, so kernels compiled
        # without it would be loaded again: they get a directory of their own (unless the user chose the cache's
        # place: a cache shared there with code compiled with the pass on can hand back such kernels, slower but
        # correct)
        extra.update(_own_cache("kltaichi-pooled-loops"))
    if arch_name == "vulkan":
        # the same control-flow-graph passes as on the CPU (above) dominate the Vulkan build too; the device's
        # compiler optimises the SPIR-V either way
        extra["cfg_optimization"] = False
        device = devices.vulkan_device_in_use(devices.vulkan_devices())
        if device is not None and devices.is_software(device):
            # lavapipe (Mesa 22.3) runs a workgroup of more than 8 invocations wrongly when some of them are
            # inactive (past the loop's end, or off in a branch) and a loop inside holds an atomic: the loops of
            # the active ones stop early. A kernel counting atomically inside a row loop, one row per invocation,
            # got 0 of 64 rows right with 128 invocations per workgroup, 256 of 300, 96 of 100 with 16; all with 8
            # or 4 (also with lavapipe's vectors 128 bits wide). The reductions lost 13-100% of the mass.
            extra["default_gpu_block_dim"] = SOFTWARE_VULKAN_BLOCK_DIM
            extra.update(_own_cache(f"kltaichi-vulkan-block-{SOFTWARE_VULKAN_BLOCK_DIM}"))  # (see above)
    try:
        with contextlib.redirect_stdout(io.StringIO()):  # Taichi prints its own banner; we report the arch
            ti.init(arch=target, default_fp=real, default_ip=ti.i32, enable_fallback=False,
                    offline_cache=True, log_level=ti.ERROR, **extra)
    except Exception:  # noqa: BLE001 - Taichi raises assorted errors for a missing backend
        return None
    used = _arch_name(ti.lang.impl.current_cfg().arch)
    if used == "vulkan" and precision == "f64" and not _vulkan_f64_works(ti):
        raise BackendError(VULKAN_F64)
    return used if (arch_name == "cpu" or used == arch_name) else None


def _vulkan_f64_works(ti) -> bool:
    """Whether this Vulkan device runs what the f64 kernels need: 64-bit floats, 64-bit integers and their
    atomics (the labelling's seeding keys), and the bit casts of kltaichi.cells.common's exp64 (a tiny kernel,
    run once)."""
    def probe(keys, out):
        for i in range(2):
            x = ti.cast(i, ti.f64) * 0.5 + 1.0
            ti.atomic_min(keys[0], ti.bit_cast(x, ti.i64))
            out[i] = x * ti.bit_cast(ti.cast(1023 + i, ti.i64) << 52, ti.f64)

    # (this module's annotations are strings, which Taichi does not evaluate)
    probe.__annotations__ = {"keys": ti.types.ndarray(dtype=ti.i64, ndim=1),
                             "out": ti.types.ndarray(dtype=ti.f64, ndim=1)}
    try:
        keys, out = np.array([1 << 62], dtype=np.int64), np.zeros(2)
        ti.kernel(probe)(keys, out)
        ti.sync()
        return bool(keys[0] == np.float64(1.0).view(np.int64) and out[0] == 1.0 and out[1] == 3.0)
    except Exception:  # noqa: BLE001 - Taichi raises assorted errors for an unsupported feature
        return False


def init(arch: str = "cpu", precision: str = "f64", threads: int | None = None) -> str:
    """Initialise Taichi once and return the name of the arch in use (``"cpu"``, ``"cuda"``, ...).

    ``arch`` is one of ``"cpu"``, ``"cuda"``, ``"vulkan"``, ``"metal"`` or ``"auto"`` (GPU backends in
    the order :data:`AUTO_ORDER`, then the CPU; Vulkan only on a device that is not a software renderer, see
    :func:`auto_candidates`). ``precision`` is ``"f64"`` (default) or ``"f32"``; f64 is refused on a Vulkan
    device that cannot run it (:data:`VULKAN_F64`), and ``"auto"`` drops to f32 on a GPU backend that has no f64
    (Metal). Calling it again with the same request returns the arch in use; a different request after engines exist
    is refused, because a second ``ti.init`` invalidates every field allocated before it. ``threads`` caps the CPU
    backend's threads (default: one per core), for several runs side by side (a sweep's workers).
    """
    global _current
    if arch not in ARCHS:
        raise BackendError(f"arch {arch!r} is not one of {', '.join(ARCHS)}")
    if precision not in PRECISIONS:
        raise BackendError(f"precision {precision!r} is not one of {', '.join(PRECISIONS)}")
    if _current is not None:
        if arch in ("auto", _current.arch) and precision == _current.precision:
            return _current.arch
        raise BackendError(
            f"Taichi already runs on {_current.arch}/{_current.precision}; it cannot be re-initialised "
            f"to {arch}/{precision} in the same process (start a new process)")
    os.environ.setdefault("ENABLE_TAICHI_HEADER_PRINT", "false")
    import taichi as ti

    _memoise_source_positions()
    _memoise_function_sources()
    candidates = auto_candidates(precision, devices.vulkan_devices()) if arch == "auto" else (arch,)
    for name in candidates:
        prec = "f32" if (arch == "auto" and name == "metal") else precision
        try:
            used = _try_init(ti, name, prec, threads)
        except BackendError:
            if arch != "auto":
                raise
            continue
        if used is not None:
            _current = Backend(arch=used, precision=prec, device=_device_name(used))
            return used
    raise BackendError(f"the Taichi backend {arch!r} is not available on this machine; use arch='cpu' or 'auto'")


#: Why f64 is refused on a Vulkan device, and what to use instead.
VULKAN_F64_REASON = "this Vulkan device does not run 64-bit floats, 64-bit integers or their atomics"
VULKAN_F64 = (f"precision 'f64' on vulkan: {VULKAN_F64_REASON}; use precision 'f32' on vulkan, or arch 'cpu' or "
              f"'cuda'")


def auto_candidates(precision: str, vulkan: tuple) -> tuple[str, ...]:
    """The backends ``arch="auto"`` tries, in order: those of :data:`AUTO_ORDER` that can run, then the CPU.
    Vulkan only where ``vulkan`` (:func:`kltaichi.devices.vulkan_devices`) holds a device that is not a
    software renderer (:func:`kltaichi.devices.is_software`: lavapipe runs the kernels slower than the CPU
    backend); in f64 only if the device runs f64 (:func:`_vulkan_f64_works`, tried by :func:`init`). Naming
    ``arch="vulkan"`` uses whatever device there is."""
    out = []
    for name in AUTO_ORDER:
        if name == "vulkan" and not any(not devices.is_software(d) for d in vulkan):
            continue
        out.append(name)
    return (*out, "cpu")


def _device_name(arch: str) -> str:
    """The name of the device an arch runs on (recorded in summary.json beside the arch)."""
    if arch == "cpu":
        return devices.cpu_name()
    if arch == "cuda":
        return devices.cuda_name()
    if arch == "vulkan":
        device = devices.vulkan_device_in_use(devices.vulkan_devices())
        return "" if device is None else device["name"]
    return ""


def current(default_arch: str = "cpu") -> Backend:
    """The backend in use, initialising with the defaults if nothing has initialised Taichi yet."""
    if _current is None:
        init(default_arch)
    assert _current is not None
    return _current


class Launcher:
    """A Taichi kernel called with less Python work per launch: same results, same kernel.

    Taichi 1.7's ``Kernel.__call__`` re-derives, at every launch, the instance key from all arguments,
    looks the compiled kernel up, and sets each argument through a chain of type tests: about 0.15 ms for
    a kernel with 30 arguments, as much as the work of a small grid's step. The first call of each argument
    signature (each array's kind, dtype, ndim and layout) goes through Taichi unchanged, compiling and
    checking everything; later calls with the same signature reuse that compiled kernel and set the
    arguments directly (arrays by pointer and shape, scalars by their annotation's kind). So scalars are not
    type-checked again after the first call: the engine, the only caller, passes the annotated types. Where
    this Taichi lacks one of the internals used, every call goes through Taichi.
    """

    __slots__ = ("kernel", "_primal", "_arrays", "_floats", "_ints", "_cache", "_ok")

    def __init__(self, kernel):
        self.kernel = kernel
        self._primal = getattr(kernel, "_primal", None)
        self._cache: dict = {}
        self._ok = False
        try:
            self._arrays, self._floats, self._ints = self._kinds(self._primal)
            self._ok = True
        except (ImportError, AttributeError, TypeError):  # another Taichi, or an argument kind not handled
            pass

    @staticmethod
    def _kinds(primal):
        """Argument positions: (arrays, real scalars, signed integer scalars); TypeError for anything else."""
        from taichi.lang.util import cook_dtype
        from taichi.types import ndarray_type, primitive_types
        from taichi.types.utils import is_signed

        arrays, floats, ints = [], [], []
        for i, arg in enumerate(primal.arguments):
            ann = arg.annotation
            if isinstance(ann, ndarray_type.NdarrayType):
                if not (ann.dtype is None or id(ann.dtype) in primitive_types.type_ids):
                    raise TypeError(f"argument {arg.name}: no fast path for arrays of {ann.dtype}")
                arrays.append(i)
            elif id(ann) in primitive_types.real_type_ids:
                floats.append(i)
            elif id(ann) in primitive_types.integer_type_ids and is_signed(cook_dtype(ann)):
                ints.append(i)
            else:
                raise TypeError(f"argument {arg.name}: no fast path for {ann}")
        return tuple(arrays), tuple(floats), tuple(ints)

    def _prepare(self, args, sig):
        """After a normal first call: the compiled kernel and program, and for each array argument its
        position and whether it is a NumPy array (None when some array cannot take the fast path)."""
        from taichi.lang import impl

        if any(key[0] == "np" and not key[3] for key in sig):  # not C-contiguous: Taichi copies it
            return None
        primal = self._primal
        if primal.return_type is not None or primal.has_print:
            return None
        t_kernel = primal.compiled_kernels[primal.ensure_compiled(*args)]
        prog = impl.get_runtime().prog
        data = prog.compile_kernel(prog.config(), prog.get_device_caps(), t_kernel)
        return t_kernel, data, prog, tuple((i, key[0] == "np") for i, key in zip(self._arrays, sig))

    @staticmethod
    def _array_key(v):
        if isinstance(v, np.ndarray):  # the dtype itself: its byte order too
            return ("np", v.dtype, v.ndim, v.flags.c_contiguous)
        return ("ti", v.dtype, len(v.shape))  # Taichi's primitive dtypes compare by value

    def __call__(self, *args):
        if not self._ok:
            return self.kernel(*args)
        key = self._array_key
        sig = tuple([key(args[i]) for i in self._arrays])
        entry = self._cache.get(sig, False)
        if entry is False:  # this signature's first call: Taichi compiles and checks everything
            result = self.kernel(*args)
            self._cache[sig] = self._prepare(args, sig)
            return result
        if entry is None:
            return self.kernel(*args)
        t_kernel, data, prog, arrays = entry
        ctx = t_kernel.make_launch_context()
        for i, numpy in arrays:
            v = args[i]
            if numpy:
                ctx.set_arg_external_array_with_shape((i,), v.ctypes.data, v.nbytes, v.shape, 0)
            else:
                ctx.set_arg_ndarray((i,), v.arr)
        for i in self._floats:
            ctx.set_arg_float((i,), float(args[i]))
        for i in self._ints:
            ctx.set_arg_int((i,), int(args[i]))
        prog.launch_kernel(data, ctx)
        return None
