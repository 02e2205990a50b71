from pathlib import Path

from rdc.config import load_config

ROOT = Path(__file__).resolve().parents[1]


def test_example_configs_are_valid():
    configs = sorted((ROOT / "configs").glob("*.yaml"))
    assert configs
    for path in configs:
        config = load_config(path)
        assert config["input"].endswith("my_scene")
