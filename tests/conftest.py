import logging
import shutil
from pathlib import Path

import pytest

import rdc.log

SHARED_DATA = Path(__file__).resolve().parents[2] / "shared" / "data"

# The session's small scene and the pipeline run on it (about 4 min): under pytest-xdist
# (README: `-n 2 --dist loadgroup`) every test that reads them runs on one worker, so that they are
# made once; a test with a module fixture runs beside the other tests of its module, for the same reason.
SMALL_SCENE_FIXTURES = {"synth_small", "synth_small_ingested", "synth_small_localized", "synth_small_registered",
                        "synth_small_rendered"}


def pytest_collection_modifyitems(config, items):
    for item in items:
        group = xdist_group(item)
        if group:
            item.add_marker(pytest.mark.xdist_group(group))


def xdist_group(item) -> str | None:
    names = set(getattr(item, "fixturenames", ()))
    if names & SMALL_SCENE_FIXTURES:
        return "synth_small"
    if "synth_small_no_gps" in names:
        return "synth_small_no_gps"
    definitions = getattr(getattr(item, "_fixtureinfo", None), "name2fixturedefs", {})
    if any(fixture.scope == "module" for defs in definitions.values() for fixture in defs):
        return item.module.__name__
    return None


@pytest.fixture(scope="session")
def synth_small(tmp_path_factory):
    """One `small` synthetic scene for the whole session (about 35 s on 2 cores)."""
    from rdc.synth.generate import generate

    out = tmp_path_factory.mktemp("synth_small")
    generate(out, preset="small", seed=3)
    return out


@pytest.fixture(scope="session")
def synth_small_no_gps(tmp_path_factory):
    """The same `small` scene without any position (`rdc synth --no-gps`), for the session; copy it
    to change it."""
    from rdc.synth.generate import generate

    out = tmp_path_factory.mktemp("synth_small_no_gps")
    generate(out, preset="small", seed=3, gps=False)
    return out


@pytest.fixture(scope="module")
def module_folder(request, tmp_path_factory):
    """A folder for a module's fixtures, removed when the module's tests are done unless one of them
    failed. Kept, the quick suite's folders come to about 6 GB, more than a CI machine once had free
    (pyproject.toml's tmp_path_retention_policy does the same for each test's tmp_path)."""
    failed_before = request.session.testsfailed
    folder = tmp_path_factory.mktemp(request.module.__name__.rsplit(".", 1)[-1])
    yield folder
    if request.session.testsfailed == failed_before:
        shutil.rmtree(folder, ignore_errors=True)


@pytest.fixture
def shared_data():
    if not SHARED_DATA.is_dir():
        pytest.skip(f"shared real data not found at {SHARED_DATA}")
    return SHARED_DATA


@pytest.fixture(scope="session")
def synth_small_ingested(synth_small):
    """The small scene after the ingest steps (workspace inside the scene folder); read it only."""
    from rdc.config import load_config
    from rdc.pipeline import Pipeline

    config = load_config(synth_small / "scene.yaml")
    Pipeline(config).run(until="prepare_videos")
    return config


@pytest.fixture(scope="session")
def synth_small_localized(synth_small_ingested):
    """The small scene through filter_trajectories (SfM, georegistration, localization)."""
    from rdc.pipeline import Pipeline

    Pipeline(synth_small_ingested).run(until="filter_trajectories")
    return synth_small_ingested


@pytest.fixture(scope="session")
def synth_small_registered(synth_small_localized):
    from rdc.pipeline import Pipeline

    Pipeline(synth_small_localized).run(until="register_lidar")
    return synth_small_localized


@pytest.fixture(scope="session")
def synth_small_rendered(synth_small_registered):
    from rdc.pipeline import Pipeline

    Pipeline(synth_small_registered).run(until="render_flow")  # depth maps and optical flow
    return synth_small_registered


@pytest.fixture(autouse=True)
def rdc_logging_reset():
    """A test (or a module fixture) calling rdc.cli.main in-process sets up the CLI's logging: the
    rdc logger stops propagating and caplog no longer sees its records. Each test starts from the
    library's default instead (no handler, propagating)."""
    logger = logging.getLogger("rdc")
    for handler in list(logger.handlers):
        logger.removeHandler(handler)
        handler.close()
    logger.propagate, logger.level = True, logging.NOTSET
    rdc.log._log_file = None  # no later crash log appended to an earlier command's file
    yield
