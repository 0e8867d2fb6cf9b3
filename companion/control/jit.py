"""Compile an NLP solver to C with gcc once, cache the shared object, reuse it.

Two depths: :func:`compiled_solver_library` compiles the solver's *functions* (model,
derivatives; the algorithm stays CasADi's C++), :func:`generated_solver_library` the *whole
solver* (the SQP loop and its QP solver as generated C, plus any extra functions). CasADi's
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


def compiled_solver_library(solver: ca.Function, name: str, cache_dir: str | Path) -> Path | None:
    """Path of a shared library with ``solver``'s dependencies compiled, or None (warned)."""
    return _compiled(name, cache_dir, lambda path: solver.generate_dependencies(path))


def generated_solver_library(
    functions: Sequence[ca.Function],
    name: str,
    cache_dir: str | Path,
    edit: Callable[[str], str] | None = None,
) -> Path | None:
    """Path of a shared library with every function of ``functions`` generated whole (an
    nlpsol with its algorithm), loadable with ``ca.external(f.name(), path)``, or None
    (warned). ``edit`` may rewrite the generated source before it is compiled."""

    def write(path: str) -> None:
        gen = ca.CodeGenerator(path, {"with_header": False})
        for f in functions:
            gen.add(f)
        gen.generate()
        if edit is not None:
            source = Path(path).read_text()
            Path(path).write_text(edit(source))

    return _compiled(name, cache_dir, write, (f"-DCASADI_MAX_NUM_THREADS={INSTANCES}",))


def _compiled(
    name: str, cache_dir: str | Path, write: Callable[[str], object], flags: Sequence[str] = ()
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
                write(f"{name}.c")
            finally:
                os.chdir(cwd)
            source = Path(tmp, f"{name}.c").read_bytes()
            cflags = (*CFLAGS, *flags)
            key = hashlib.sha256(source + " ".join(cflags).encode()).hexdigest()[:16]
            target = cache / f"{name}_{key}.so"
            if target.exists():
                return target
            built = Path(tmp, f"{name}.so")
            proc = subprocess.run(
                [cc, *cflags, f"{name}.c", "-o", built.name, "-lm"],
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
