import os

from hypothesis import HealthCheck, settings

# The first call of a numba kernel compiles it, which blows hypothesis' default deadline.
settings.register_profile("dev", deadline=None, max_examples=50,
                          suppress_health_check=[HealthCheck.too_slow])
settings.register_profile("ci", deadline=None, max_examples=50, derandomize=True,
                          suppress_health_check=[HealthCheck.too_slow])
settings.load_profile("ci" if os.environ.get("CI") else os.environ.get("HYPOTHESIS_PROFILE", "dev"))


import pytest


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
def regen_golden(request):
    return request.config.getoption("--regen-golden")
