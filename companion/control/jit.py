"""Compile an NLP solver to C with gcc once, cache the shared object, reuse it.

Two depths: :func:`compiled_solver_library` compiles the solver's *functions* (model,
derivatives; the algorithm stays CasADi's C++), CasADi's own or the same functions built per
stage (:mod:`companion.control.staged`); :func:`generated_solver_library` the *whole solver*
(the SQP loop and its QP solver as generated C, plus any extra functions). CasADi's
``jit`` option recompiles at every start; here the generated C code is hashed and the ``.so``
stored as ``<cache_dir>/<name>_<hash>.so``, so the daemon and the tests compile each problem
once per machine. No compiler, or a failing one, returns None and the caller uses the
interpreted path (with a logged warning) instead of failing.
"""

from __future__ import annotations

import hashlib
import logging
import os
import shutil
import subprocess
import tempfile
from collections.abc import Callable, Sequence
from pathlib import Path

import casadi as ca

log = logging.getLogger(__name__)

CFLAGS = ("-O2", "-fPIC", "-shared")
# A generated solver keeps one static memory slot per live instance (CasADi's default is 1:
# a second RobustNMPC of the same problem in one process would find none and crash).
INSTANCES = 256


def compiler() -> str | None:
    """The C compiler to use: ``$CC`` if set, else gcc or cc on PATH, else None."""
    for name in (os.environ.get("CC"), "gcc", "cc"):
        if name and shutil.which(name):
            return name
    return None


def compiled_solver_library(
    solver: ca.Function,
    name: str,
    cache_dir: str | Path,
    oracle: Sequence[ca.Function] | None = None,
) -> Path | None:
    """Path of a shared library with ``solver``'s dependencies compiled, or None (warned):
    CasADi's own, or ``oracle`` (the same functions, by name) when given."""

    def write(path: str) -> list[str]:
        if oracle is None:
            solver.generate_dependencies(path)
        else:
            _generate(oracle, path)
        return [path]

    return _compiled(name, cache_dir, write)


def generated_solver_library(
    functions: Sequence[ca.Function],
    name: str,
    cache_dir: str | Path,
    edit: Callable[[str], str] | None = None,
    oracle: Sequence[ca.Function] | None = None,
) -> Path | None:
    """Path of a shared library with every function of ``functions`` generated whole (an
    nlpsol with its algorithm), loadable with ``ca.external(f.name(), path)``, or None
    (warned). ``edit`` may rewrite the generated source before it is compiled. ``oracle``:
    the functions an nlpsol loaded from a library calls (generated as externals), compiled
    into the same library and bound to it (-Bsymbolic: another library's functions of the
    same names are never called instead)."""

    def write(path: str) -> list[str]:
        _generate(functions, path)
        if edit is not None:
            source = Path(path).read_text()
            Path(path).write_text(edit(source))
        if not oracle:
            return [path]
        extra = f"{path[:-2]}_oracle.c"
        _generate(oracle, extra)
        return [path, extra]

    flags = [f"-DCASADI_MAX_NUM_THREADS={INSTANCES}"] + (["-Wl,-Bsymbolic"] if oracle else [])
    return _compiled(name, cache_dir, write, flags)


def compiled_c_library(name: str, source: str, cache_dir: str | Path) -> Path | None:
    """Path of a shared library compiled from the C ``source``, or None (warned)."""

    def write(path: str) -> list[str]:
        Path(path).write_text(source)
        return [path]

    return _compiled(name, cache_dir, write)


def _generate(functions: Sequence[ca.Function], path: str) -> None:
    gen = ca.CodeGenerator(path, {"with_header": False})
    for f in functions:
        gen.add(f)
    gen.generate()


def _compiled(
    name: str,
    cache_dir: str | Path,
    write: Callable[[str], list[str]],
    flags: Sequence[str] = (),
) -> Path | None:
    cc = compiler()
    if cc is None:
        log.warning("no C compiler found: NMPC runs without code generation (slower)")
        return None
    cache = Path(cache_dir).expanduser()
    try:
        cache.mkdir(parents=True, exist_ok=True)
        with tempfile.TemporaryDirectory(dir=cache) as tmp:
            cwd = os.getcwd()
            try:
                # CasADi's generators write into the working directory.
                os.chdir(tmp)
                sources = write(f"{name}.c")
            finally:
                os.chdir(cwd)
            source = b"".join(Path(tmp, f).read_bytes() for f in sources)
            cflags = (*CFLAGS, *flags)
            key = hashlib.sha256(source + " ".join(cflags).encode()).hexdigest()[:16]
            target = cache / f"{name}_{key}.so"
            if target.exists():
                return target
            built = Path(tmp, f"{name}.so")
            proc = subprocess.run(
                [cc, *cflags, *sources, "-o", built.name, "-lm"],
                cwd=tmp,
                capture_output=True,
                text=True,
                timeout=600,
                check=False,
            )
            if proc.returncode != 0:
                log.warning(
                    "compiling the NMPC failed (%s): running without code generation",
                    proc.stderr.strip()[:500],
                )
                return None
            # Atomic: a concurrent process either sees no file or the whole one.
            os.replace(built, target)
            return target
    except (OSError, subprocess.SubprocessError, RuntimeError) as exc:
        log.warning("code generation unavailable (%s): running without it", exc)
        return None
