from dataclasses import dataclass, field

import pytest

from drivebet.config import apply_overrides, from_dict, load_config, require, to_dict
from drivebet.errors import ConfigError


@dataclass
class Inner:
    steps: int = 10
    lr: float = 1e-3

    def __post_init__(self):
        require(self.steps > 0, "steps", f"must be > 0, got {self.steps}")


@dataclass
class Outer:
    name: str = "x"
    train: Inner = field(default_factory=Inner)
    sizes: tuple[int, ...] = (1, 2)


def test_defaults_and_nested_values_load():
    cfg = from_dict(Outer, {"train": {"steps": 5, "lr": 1}, "sizes": [3]})
    assert cfg.train.steps == 5 and cfg.train.lr == 1.0 and isinstance(cfg.train.lr, float)
    assert cfg.sizes == (3,)
    assert to_dict(cfg) == {"name": "x", "train": {"steps": 5, "lr": 1.0}, "sizes": [3]}


def test_unknown_key_is_named_with_its_dotted_path():
    with pytest.raises(ConfigError, match=r"train\.stepz"):
        from_dict(Outer, {"train": {"stepz": 5}})


def test_wrong_type_and_impossible_value_are_named():
    with pytest.raises(ConfigError, match=r"train\.steps: expected an integer"):
        from_dict(Outer, {"train": {"steps": "many"}})
    with pytest.raises(ConfigError, match=r"train\.steps: must be > 0"):
        from_dict(Outer, {"train": {"steps": 0}})


def test_overrides_parse_yaml_values(tmp_path):
    p = tmp_path / "c.yaml"
    p.write_text("name: a\ntrain:\n  steps: 3\n")
    cfg = load_config(p, Outer, ["train.steps=200", "train.lr=0.5"])
    assert (cfg.name, cfg.train.steps, cfg.train.lr) == ("a", 200, 0.5)
    with pytest.raises(ConfigError, match="expected key=value"):
        apply_overrides({}, ["train.steps"])


def test_missing_and_broken_files_name_the_file(tmp_path):
    with pytest.raises(ConfigError, match="nope.yaml: config file not found"):
        load_config(tmp_path / "nope.yaml", Outer)
    bad = tmp_path / "bad.yaml"
    bad.write_text("a: [1, 2\n")
    with pytest.raises(ConfigError, match="bad.yaml: not valid YAML"):
        load_config(bad, Outer)
