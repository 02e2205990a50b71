import pytest
import yaml

from rdc.config import SCHEMA, Option, defaults_yaml, load_config, validate
from rdc.errors import ConfigError


def _write(tmp_path, text):
    path = tmp_path / "scene.yaml"
    path.write_text(text)
    return path


def test_defaults_yaml_is_valid_yaml_and_equals_the_defaults(tmp_path):
    parsed = yaml.safe_load(defaults_yaml())
    assert validate(parsed, tmp_path) == validate({}, tmp_path)
    assert "# projected CRS" in defaults_yaml()


def test_every_option_has_a_doc_and_a_default_of_its_type():
    def walk(schema, prefix=""):
        for key, spec in schema.items():
            if isinstance(spec, dict):
                yield from walk(spec, prefix + key + ".")
            else:
                yield prefix + key, spec

    options = list(walk(SCHEMA))
    assert options
    for key, spec in options:
        assert isinstance(spec, Option) and spec.doc, key
        if spec.default is not None:
            types = spec.type if isinstance(spec.type, tuple) else (spec.type,)
            assert isinstance(spec.default, types), key


def test_paths_are_resolved_relative_to_the_config_file(tmp_path):
    config = load_config(_write(tmp_path, "input: data\nworkspace: ws\n"))
    assert config["input"] == str((tmp_path / "data").resolve())
    assert config["workspace"] == str((tmp_path / "ws").resolve())
    assert config["output"] == str((tmp_path / "output").resolve())


def test_unknown_key_names_the_path_and_the_nearest_key(tmp_path):
    with pytest.raises(ConfigError) as err:
        load_config(_write(tmp_path, "input: data\nworkspce: ws\n"))
    assert str(err.value) == "workspce: unknown key (did you mean 'workspace'?)"


def test_wrong_type_names_the_key_path(tmp_path):
    with pytest.raises(ConfigError) as err:
        load_config(_write(tmp_path, "input: data\ncrs: 12\n"))
    assert str(err.value) == "crs: expected str, got 12"


def test_missing_input_is_an_error(tmp_path):
    with pytest.raises(ConfigError, match="input: required"):
        load_config(_write(tmp_path, "workspace: ws\n"))


def test_invalid_yaml_names_the_line(tmp_path):
    with pytest.raises(ConfigError, match="line 2"):
        load_config(_write(tmp_path, "input: data\nworkspace: ws: x\n"))


def test_nested_option_errors_name_the_full_path(tmp_path, monkeypatch):
    schema = {"sec": {"icp": {"max_iterations": Option(30, int, "iterations", min=1)}}}
    monkeypatch.setattr("rdc.config.SCHEMA", schema)
    with pytest.raises(ConfigError) as err:
        validate({"sec": {"icp": {"max_iterations": "abc"}}}, tmp_path)
    assert str(err.value) == "sec.icp.max_iterations: expected int, got 'abc'"
    with pytest.raises(ConfigError) as err:
        validate({"sec": {"icp": {"max_iterations": 0}}}, tmp_path)
    assert str(err.value) == "sec.icp.max_iterations: must be >= 1, got 0"
    with pytest.raises(ConfigError) as err:
        validate({"sec": {"icp": {"max_iteration": 3}}}, tmp_path)
    assert str(err.value) == "sec.icp.max_iteration: unknown key (did you mean 'max_iterations'?)"
    assert validate({"sec": {"icp": {"max_iterations": 7}}}, tmp_path)["sec"]["icp"]["max_iterations"] == 7
