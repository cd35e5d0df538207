import pytest

from scenarios import spec


@pytest.fixture
def fake_source(monkeypatch, tmp_path):
    """Register the test-only 'fake' source and give the test its own cache folder."""
    monkeypatch.setitem(spec.SOURCES, "fake", "tests.scenarios.fake_source")
    monkeypatch.setenv("SIMLOOP_CACHE", str(tmp_path / "cache"))
    return "fake"
