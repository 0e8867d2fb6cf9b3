"""Compile an NLP solver's functions with gcc once, cache the shared object, reuse it.

CasADi's ``jit`` option recompiles at every start; here the solver's generated C code is hashed
and the ``.so`` stored as ``<cache_dir>/<name>_<hash>.so``, so the daemon and the tests compile
each problem once per machine. No compiler, or a failing one, returns None and the caller uses
the interpreted functions (with a logged warning) instead of failing.
"""

from __future__ import annotations

import hashlib
import logging
import os
import shutil
import subprocess
import tempfile
from pathlib import Path

import casadi as ca

log = logging.getLogger(__name__)

CFLAGS = ("-O2", "-fPIC", "-shared")


def compiler() -> str | None:
    """The C compiler to use: ``$CC`` if set, else gcc or cc on PATH, else None."""
    for name in (os.environ.get("CC"), "gcc", "cc"):
        if name and shutil.which(name):
            return name
    return None


def compiled_solver_library(solver: ca.Function, name: str, cache_dir: str | Path) -> Path | None:
    """Path of a shared library with ``solver``'s dependencies compiled, or None (warned)."""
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
                # generate_dependencies writes into the working directory.
                os.chdir(tmp)
                solver.generate_dependencies(f"{name}.c")
            finally:
                os.chdir(cwd)
            source = Path(tmp, f"{name}.c").read_bytes()
            key = hashlib.sha256(source + " ".join(CFLAGS).encode()).hexdigest()[:16]
            target = cache / f"{name}_{key}.so"
            if target.exists():
                return target
            built = Path(tmp, f"{name}.so")
            proc = subprocess.run(
                [cc, *CFLAGS, f"{name}.c", "-o", built.name, "-lm"],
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
