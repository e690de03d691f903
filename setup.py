"""Build hook: compile the numba kernels into the package while it is built (the project's
metadata is in pyproject.toml)."""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
from pathlib import Path

from setuptools import setup
from setuptools.command.build_py import build_py


class BuildPyWithKernels(build_py):
    """build_py, then ``python -m cdl_el.precompile`` on the built package: numba writes its
    cache into the package's ``__pycache__`` folders, which the wheel carries, so the first
    run after ``pip install .`` does not wait on the compiler. Best effort: if it fails, the
    kernels compile on first use. ``CDL_EL_NO_PRECOMPILE=1`` skips it."""

    def run(self) -> None:
        super().run()
        if os.environ.get("CDL_EL_NO_PRECOMPILE"):
            return
        copy_modification_times(Path(__file__).resolve().parent / "cdl_el",
                                Path(self.build_lib) / "cdl_el")
        env = {**os.environ, "PYTHONPATH": os.path.abspath(self.build_lib)}
        try:
            subprocess.run([sys.executable, "-m", "cdl_el.precompile"], cwd=self.build_lib,
                           env=env, check=True, timeout=1800)
        except (OSError, subprocess.SubprocessError) as exc:
            print(f"cdl-el: kernels not precompiled ({exc}); they compile on first use",
                  file=sys.stderr)
            return
        self._warm_the_source_tree()

    def _warm_the_source_tree(self) -> None:
        """The compiled kernels copied into the source tree's ``__pycache__`` folders too.

        ``python -m pytest`` in a checkout imports the package from the checkout, not from
        where it was installed, and each test worker would compile every kernel again
        (about 20 s of both cores at the suite's start). numba keys each cache by its
        source file (its contents from numba 0.68 on, its modification time and size
        before: :func:`copy_modification_times` makes the built sources' times the
        checkout's), and the learner's stamp by the contents of the learner's sources
        (cdl_el/learner/cache.py), so the copies load only while the sources are the ones
        built here; an edit makes them stale as usual. Best effort: a read-only tree keeps
        compiling on first use.
        """
        built = Path(self.build_lib) / "cdl_el"
        source = Path(__file__).resolve().parent / "cdl_el"
        if not source.is_dir() or not built.is_dir() or source.resolve() == built.resolve():
            return
        try:
            mirror_kernel_caches(built, source)
        except OSError as exc:
            print(f"cdl-el: kernels not copied into the source tree ({exc})", file=sys.stderr)


def copy_modification_times(source: Path, built: Path) -> None:
    """Give each ``.py`` file under ``built`` the modification time (to the nanosecond) of
    the same file under ``source``, where that has the same contents: distutils' copy keeps
    whole seconds only, and numba before 0.68 stamps its caches with the source's time and
    size, so caches compiled in ``built`` would never load in ``source``."""
    for path in built.rglob("*.py"):
        original = source / path.relative_to(built)
        try:
            if original.read_bytes() == path.read_bytes():
                stat = original.stat()
                os.utime(path, ns=(stat.st_atime_ns, stat.st_mtime_ns))
        except OSError:
            continue


#: The files of numba's cache and the learner's stamp (cdl_el/learner/cache.py), in the
#: order they are put in place: data files, then the indices that name them, the stamp last.
CACHE_FILES = ("*.nbc", "*.nbi", "*.stamp")


def mirror_kernel_caches(built: Path, source: Path) -> None:
    """Every ``__pycache__`` folder of the package ``built`` that has a module folder in
    ``source``: its numba caches (``*.nbi``, ``*.nbc``) and the learner's stamp copied
    there, in place of those it had. Mirrored, not merged: a cache the build did not make
    (a signature compiled later, maybe from older inlined code) would otherwise pass for
    current under the copied stamp. Each file is written under a temporary name and moved
    into place (a process loading a kernel meanwhile reads the old file or the new one,
    never half of one), in the order of :data:`CACHE_FILES`."""
    for folder in built.rglob("__pycache__"):
        target = source / folder.relative_to(built)
        if not target.parent.is_dir():
            continue
        target.mkdir(exist_ok=True)
        files = [f for pattern in CACHE_FILES for f in sorted(folder.glob(pattern))]
        names = {f.name for f in files}
        for old in [f for pattern in CACHE_FILES for f in target.glob(pattern)]:
            if old.name not in names:
                old.unlink()
        for cached in files:
            partial = target / f".{cached.name}.{os.getpid()}.tmp"
            shutil.copy2(cached, partial)
            os.replace(partial, target / cached.name)


setup(cmdclass={"build_py": BuildPyWithKernels})
