import os

from hypothesis import HealthCheck, settings

# The first call of a numba kernel compiles it, which blows hypothesis' default deadline.
# Every run draws the same examples (derandomize), so a test that passed once passes again: a
# property failure is found by `HYPOTHESIS_PROFILE=explore`, which draws fresh ones, or `make fuzz`.
settings.register_profile("default", deadline=None, max_examples=50, derandomize=True,
                          suppress_health_check=[HealthCheck.too_slow])
settings.register_profile("explore", deadline=None, max_examples=200,
                          suppress_health_check=[HealthCheck.too_slow])
settings.load_profile(os.environ.get("HYPOTHESIS_PROFILE", "default"))


import pytest


def pytest_configure(config):
    config.addinivalue_line("markers", "slow: DAgger, the reproduction and the benchmarks (make test-fast skips them)")


def pytest_addoption(parser):
    parser.addoption("--regen-golden", action="store_true", default=False,
                     help="rewrite tests/golden/*.json from the current code instead of comparing")


@pytest.fixture(scope="session", autouse=True)
def _private_warmup_cache(tmp_path_factory):
    """Tests never read or write the user's warm-up cache."""
    path = tmp_path_factory.mktemp("microsim_cache")
    old = os.environ.get("MICROSIM_CACHE")
    os.environ["MICROSIM_CACHE"] = str(path)
    yield path
    if old is None:
        os.environ.pop("MICROSIM_CACHE", None)
    else:
        os.environ["MICROSIM_CACHE"] = old


@pytest.fixture
def refused(tmp_path, capsys):
    """refused(main, argv, needle): a command-line main given bad input answers with exit status 2
    and one stderr line holding `needle`, no traceback, and writes nothing to its --out folder."""
    def check(main, argv, needle):
        out = tmp_path / "o"
        try:
            rc = main([*argv, "--out", str(out)])
        except SystemExit as e:  # argparse's own errors
            rc = e.code
        err = capsys.readouterr().err
        lines = err.strip().splitlines()
        assert rc == 2, err
        assert len(lines) == 1 and needle in lines[0] and "Traceback" not in err, err
        assert not out.exists()
    return check


@pytest.fixture
def regen_golden(request):
    return request.config.getoption("--regen-golden")
