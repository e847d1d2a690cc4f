"""The garbage collector around the package's import and the CLI's exit (`pireps_torch.startup`)."""

from __future__ import annotations

import gc
import subprocess
import sys

import pytest

from pireps_torch.startup import collection_deferred


@pytest.mark.parametrize("enabled", [True, False])
def test_collection_deferred_restores_the_collector(enabled):
    was = gc.isenabled()
    try:
        gc.enable() if enabled else gc.disable()
        with pytest.raises(RuntimeError), collection_deferred():
            assert not gc.isenabled()
            raise RuntimeError
        assert gc.isenabled() is enabled
    finally:
        gc.enable() if was else gc.disable()


@pytest.mark.parametrize("enabled", [True, False])
def test_importing_the_package_leaves_the_collector_as_it_was(enabled):
    code = (
        "import gc\n"
        f"gc.enable() if {enabled} else gc.disable()\n"
        "import pireps_torch\n"
        f"assert gc.isenabled() is {enabled}, gc.isenabled()\n"
        "assert gc.get_freeze_count() == 0  # a library import freezes nothing\n"
    )
    subprocess.run([sys.executable, "-c", code], check=True)


def test_the_cli_freezes_the_imported_modules_and_the_rest_at_exit(tmp_path):
    """`cli.main` freezes what is imported when it starts and, through ``atexit``, what is
    left at the end; garbage made after the freeze is still collected."""
    code = (
        "import atexit, gc, sys\n"
        "from pireps_torch import cli\n"
        "def _report():\n"  # registered before main's handler: runs after it
        "    print(gc.get_freeze_count(), len(gc.get_objects()))\n"
        "atexit.register(_report)\n"
        "class Cycle:\n"
        "    pass\n"
        "def _cycle(config):\n"  # main's job, after the freeze: a cycle to collect
        "    c = Cycle(); c.self = c; del c\n"
        "    assert gc.get_freeze_count() > 10_000\n"
        "    assert gc.collect() >= 1\n"
        "cli.run = _cycle\n"
        "sys.argv = ['pireps-train', 'hydra.run.dir=' + sys.argv[1]]\n"
        "cli.main()\n"
    )
    done = subprocess.run(
        [sys.executable, "-c", code, str(tmp_path)], check=True, capture_output=True, text=True
    )
    frozen, tracked = map(int, done.stdout.split()[-2:])
    assert frozen > 10_000 and tracked < 100  # at exit everything left is frozen
