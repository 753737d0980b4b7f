"""Finding a working LLVM for Dr.Jit before Sionna RT is imported.

Sionna RT runs on the CPU through Dr.Jit's LLVM backend. With the LLVM 15 that these
machines ship, the solver aborts the whole process (SIGABRT, not an exception), so the
project points ``DRJIT_LIBLLVM_PATH`` at libLLVM 19 itself and refuses to import Sionna
when it cannot find one.
"""

from __future__ import annotations

import ctypes
import os
import sys
from pathlib import Path

LLVM_ENV = "DRJIT_LIBLLVM_PATH"
LLVM_CANDIDATES = (
    "/usr/lib/x86_64-linux-gnu/libLLVM.so.19.1",
    "/usr/lib/x86_64-linux-gnu/libLLVM-19.so",
    "/usr/lib/aarch64-linux-gnu/libLLVM.so.19.1",
    "/usr/lib/aarch64-linux-gnu/libLLVM-19.so",
    "/usr/lib/llvm-19/lib/libLLVM.so.19.1",
    "/usr/lib/llvm-19/lib/libLLVM-19.so",
)
INSTALL_HINT = "install Debian's libllvm19 (`apt-get install libllvm19`; `make setup` does it as root)"


class LLVMNotFoundError(RuntimeError):
    """No usable libLLVM 19 for Dr.Jit; the message says how to install one."""


def find_llvm() -> str:
    """Path of a loadable libLLVM 19 (``$DRJIT_LIBLLVM_PATH`` if set and usable).

    Raises:
        LLVMNotFoundError: none is installed, or the one named by the variable is not LLVM 19.
    """
    chosen = os.environ.get(LLVM_ENV)
    if chosen:
        if "19" not in Path(chosen).name:
            raise LLVMNotFoundError(
                f"{LLVM_ENV}={chosen} is not libLLVM 19; Dr.Jit aborts the process with "
                f"other versions here. Unset it (uram-sim finds libLLVM 19 itself) or {INSTALL_HINT}"
            )
        candidates = [chosen]
    else:
        candidates = [*LLVM_CANDIDATES, *sorted(str(p) for p in Path("/usr/lib").glob("*/libLLVM*19*.so*"))]
    for path in candidates:
        if Path(path).is_file():
            try:
                ctypes.CDLL(path)
            except OSError:
                continue
            return path
    raise LLVMNotFoundError(
        f"Sionna RT needs libLLVM 19 for Dr.Jit on the CPU and none was found "
        f"(looked for {', '.join(candidates[:3])}, ...); {INSTALL_HINT}"
    )


def import_sionna_rt():
    """Import ``sionna.rt`` with a working LLVM, or raise :class:`LLVMNotFoundError`.

    Safe to call repeatedly; the variable is set before the first import only.
    """
    if "sionna.rt" not in sys.modules:
        os.environ[LLVM_ENV] = find_llvm()
    import sionna.rt as rt

    return rt
