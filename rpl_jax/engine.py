"""Which MJX engine steps the kitchen (MJX's JAX engine or its Warp engine), and Warp's capacity bookkeeping.

MJX 3.17 has two engines behind one API: the JAX engine (`mjx.put_model(m)`; pure XLA, runs anywhere, evaluates
every candidate contact pair every step with fixed-size arrays) and the Warp engine (`impl="warp"`: MuJoCo Warp
kernels called through JAX FFI, inside jit/vmap/scan; needs `warp-lang`, the `warp` extra, and a CUDA GPU). They
take the same `mjx.Model`/`mjx.Data` and give the same physics to float32 precision on the same MjModel; they
differ in speed and in what they accept (the JAX engine rejects the stock scene's meshes; Warp runs it).

`resolve_engine("auto")` is Warp when JAX's default backend is a GPU and warp imports, else JAX. Asking for Warp
where it cannot run is a one-line error naming the fix, raised before anything compiles. (MuJoCo Warp also runs on
a CPU, slowly; `RPL_WARP_ON_CPU=1` allows that, for debugging the Warp path on a machine without a GPU.)

Warp preallocates its contacts and constraint rows:
  naconmax  one contact pool shared by all worlds of a call: a contact past it is not written;
  njmax     constraint rows per world, a strict per-world limit.
Each world carries an overflow bitmask (`data._impl.overflow`, OR-ed by the kernels). The env clears it before
every control step and reads it after (`overflow_flags`): a capacity bit (contacts, rows, collision buffers) marks
the world invalid, so an undersized pool can never pass silently; the solver's iteration-limit bits are counted as
metrics instead of being printed by every kernel (`quiet_warp_model` turns the console warnings off).
"""

from __future__ import annotations

import contextlib
import importlib.util
import io
import os
import sys

ENGINES = ("auto", "jax", "warp")
WARP_ON_CPU_ENV_VAR = "RPL_WARP_ON_CPU"
WARP_VERBOSE_ENV_VAR = "RPL_WARP_VERBOSE"  # keep warp-lang's console output (`quiet_warp`)

# MuJoCo Warp's OverflowType bits (mujoco_warp/_src/types.py), restated so that decoding needs no warp import.
NEFC, NJMAX_NNZ, BROADPHASE, NARROWPHASE, CCD, HFIELD, CONTACT_MATCH, NVMAX, EPA_HORIZON = (1 << k for k in range(9))
ITERATIONS, LS_ITERATIONS = 1 << 9, 1 << 10
# Bits that mean something was dropped (a contact, a constraint row, a collision candidate): the world is wrong.
CAPACITY_BITS = NEFC | NJMAX_NNZ | BROADPHASE | NARROWPHASE | CCD | HFIELD | CONTACT_MATCH | NVMAX | EPA_HORIZON
CAPACITY_FIX = {  # bit -> what to raise (KitchenModelConfig fields)
    NEFC: "constraints_per_world (Warp's njmax)",
    NJMAX_NNZ: "constraints_per_world (Warp's njmax)",
    BROADPHASE: "contacts_per_world or max_worlds (Warp's naconmax = their product)",
    NARROWPHASE: "contacts_per_world or max_worlds (Warp's naconmax = their product)",
    CCD: "contacts_per_world or max_worlds (Warp's naccdmax = naconmax)",
}


_MJX_IMPORT_LINES = ("Failed to import warp:", "Failed to import mujoco_warp:")
_import_messages: list[str] = []  # what mujoco.mjx said about warp at import, for resolve_engine's error


def import_mjx():
    """`mujoco.mjx`, imported without its "Failed to import warp" lines (mujoco.mjx prints them at import when
    warp-lang is absent; they read like a broken install although the JAX engine is complete). The lines are kept
    for the error raised if the Warp engine is asked for; anything else printed at import is passed through."""
    if "mujoco.mjx" in sys.modules:
        from mujoco import mjx

        return mjx
    buf = io.StringIO()
    with contextlib.redirect_stdout(buf):
        from mujoco import mjx
    for line in buf.getvalue().splitlines():
        if line.startswith(_MJX_IMPORT_LINES):
            _import_messages.append(line)
        else:
            print(line)
    return mjx


def quiet_warp() -> None:
    """Turn off warp-lang's informational console output (its start-up banner and a "Module ... load on device"
    line per kernel module it builds or loads: ~40 lines on a run's first Warp call) by raising
    `warp.config.log_level` to warnings, before warp initialises. Errors and warnings still print;
    `RPL_WARP_VERBOSE=1` keeps everything."""
    import warp

    if not os.environ.get(WARP_VERBOSE_ENV_VAR):
        warp.config.log_level = warp.LOG_WARNING


def warp_installed() -> bool:
    """True if MJX's Warp engine can be used here (warp-lang imports and the bundled mujoco_warp with it)."""
    if importlib.util.find_spec("warp") is None:
        return False
    quiet_warp()
    import_mjx()
    from mujoco.mjx import warp as mjxw

    return bool(mjxw.WARP_INSTALLED)


def resolve_engine(engine: str, backend: str | None = None) -> str:
    """"auto" | "jax" | "warp" -> "jax" or "warp". `backend` defaults to JAX's default backend.

    Raises ValueError (one line, naming the fix) for an unknown name, or for "warp" without warp-lang or without a
    CUDA GPU (unless $RPL_WARP_ON_CPU is set)."""
    if engine not in ENGINES:
        raise ValueError(f"engine must be one of {list(ENGINES)}, got {engine!r}")
    if engine == "jax":
        return "jax"
    if backend is None:
        import jax

        backend = jax.default_backend()
    on_gpu = backend in ("gpu", "cuda")
    if engine == "auto":
        return "warp" if on_gpu and warp_installed() else "jax"
    if not warp_installed():
        said = f" (mujoco.mjx: {_import_messages[0]})" if _import_messages else ""
        raise ValueError(f"engine='warp' needs warp-lang: pip install -e '.[warp]', or use engine='jax' / 'auto'{said}")
    if not on_gpu and not os.environ.get(WARP_ON_CPU_ENV_VAR):
        raise ValueError(f"engine='warp' needs a CUDA GPU (JAX's default backend is {backend}); use engine='jax' or "
                         f"'auto' (or set {WARP_ON_CPU_ENV_VAR}=1 to run MuJoCo Warp on the CPU, slowly)")
    return "warp"


STOCK_ON_JAX = ("scene='stock' needs engine='warp' (MJX's JAX engine rejects the stock scene's meshes); use "
                "scene='edited', engine='warp' on a GPU, or C MuJoCo (--physics c)")


def resolve_model_engine(model_config, mjx: bool = True) -> str:
    """The engine of a `KitchenModelConfig` ("jax" or "warp"), checked against its scene: one-line ValueErrors as
    `resolve_engine`'s, and, where MJX will step it (`mjx`), for the stock scene on the JAX engine (which rejects
    its meshes; C MuJoCo runs it)."""
    engine = resolve_engine(model_config.engine)
    if mjx and model_config.scene == "stock" and engine == "jax":
        raise ValueError(STOCK_ON_JAX)
    return engine


def check_engines(config, mjx: bool = True) -> None:
    """Resolve every `KitchenModelConfig` inside a (nested) dataclass config, so that a CLI rejects an engine that
    cannot run here before anything compiles; `mjx` False: the run steps the kitchen in C MuJoCo only."""
    import dataclasses

    from rpl_jax.kitchen_model import KitchenModelConfig

    if isinstance(config, KitchenModelConfig):
        resolve_model_engine(config, mjx)
    elif dataclasses.is_dataclass(config) and not isinstance(config, type):
        for f in dataclasses.fields(config):
            check_engines(getattr(config, f.name), mjx)


def warp_graph_mode(name: str):
    """`KitchenModelConfig.warp_graph_mode` ("warp", "jax", "none", "warp_staged", "warp_staged_ex") -> warp's
    `JaxCallableGraphMode` member, for `mjx.put_model(..., graph_mode=)`. On a CPU device MJX needs "jax"
    (no CUDA graphs), whatever is asked."""
    import jax
    import warp

    if jax.default_backend() == "cpu":
        name = "jax"
    return getattr(warp.JaxCallableGraphMode, name.upper())


def quiet_warp_model(mx):
    """An `mjx.Model` of the Warp engine with MuJoCo Warp's console overflow warnings off (`opt.warn_overflow = 0`;
    fixed at trace time). The conditions are still flagged in each world's overflow bitmask, which the env reads."""
    opt = mx.opt
    return mx.replace(opt=opt.replace(_impl=opt._impl.replace(warn_overflow=0)))


def capacity_message(bits: int) -> str:
    """A one-line description of a capacity overflow bitmask: what ran out and which setting to raise."""
    names = {NEFC: "constraint rows (njmax)", NJMAX_NNZ: "constraint Jacobian non-zeros",
             BROADPHASE: "broadphase candidates (naconmax)", NARROWPHASE: "contacts (naconmax)",
             CCD: "CCD contacts (naccdmax)", HFIELD: "height-field contacts", CONTACT_MATCH: "contact-sensor matches",
             NVMAX: "island dofs (nvmax)", EPA_HORIZON: "EPA horizon"}
    hit = [b for b in names if bits & b]
    fixes = sorted({CAPACITY_FIX[b] for b in hit if b in CAPACITY_FIX})
    return (f"MuJoCo Warp ran out of {', '.join(names[b] for b in hit) or 'nothing'}"
            + (f"; raise KitchenModelConfig.{' / '.join(fixes)}" if fixes else ""))
