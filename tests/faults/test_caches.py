"""An unwritable cache through the real command: one warning line naming the cache and why,
and the job goes on without caching (SUMO networks built in a scratch folder that is gone when
the command ends); exit 0 and the output written."""

from pathlib import Path

import pytest

from scenarios.sumo.networks import NETS_FOLDER
from simloop.errors import shown
from tests.command import run_simloop
from tests.faults.test_paths_and_signals import tmpfs

GENERATE = ["generate", "--samples", "20", "--quiet"]


def assert_warned_and_done(done, cache: Path, reason: str, out: Path) -> None:
    """Exit 0, the output written, and one warning naming the cache (or its sample-set or SUMO
    folder, shortened as every echoed path is) and why."""
    assert done.returncode == 0, done.stderr
    (warning,) = done.stderr.splitlines()
    assert warning.startswith("simloop: warning: cache "), warning
    path, _, rest = warning.removeprefix("simloop: warning: cache ").rpartition(f": {reason}")
    named = {shown(folder) for folder in (cache, cache / "samples", cache / NETS_FOLDER)}
    assert rest == "; going on without caching" and path in named, warning
    assert out.stat().st_size > 0


def test_a_cache_that_is_a_file_is_a_warning_and_the_job_goes_on(tmp_path):
    cache = tmp_path / "cache"
    cache.write_text("not a folder")
    out = tmp_path / "w.npz"
    done = run_simloop([*GENERATE, "highway:merge", "--out", str(out)], cache)
    assert_warned_and_done(done, cache, "exists and is not a folder", out)
    assert cache.read_text() == "not a folder"


@pytest.mark.parametrize("spec", ["highway:merge", "sumo:merge"])
def test_a_read_only_cache_is_a_warning_and_the_job_goes_on_uncached(tmp_path, spec):
    # the command's temporary folder: its scratch folders go there. Longer than a Unix socket's
    # path may be: the SUMO worker's forkserver failed with "AF_UNIX path too long" below it.
    scratch = tmp_path / f"tmp-{'x' * 100}"
    scratch.mkdir()
    with tmpfs(tmp_path / "cache", "ro") as cache:
        out = tmp_path / "w.npz"
        done = run_simloop([*GENERATE, spec, "--out", str(out)], cache, env={"TMPDIR": scratch})
        assert_warned_and_done(done, cache, "read-only file system", out)
        assert list(cache.iterdir()) == []
    assert list(scratch.iterdir()) == []
