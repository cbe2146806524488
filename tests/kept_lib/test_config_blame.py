"""A config error names the input that set the bad field (issue 37 point 7): the override, or the one file
that holds the field, never every file that was read; and it names the value once."""

from __future__ import annotations

import pytest
from pydantic import BaseModel, ConfigDict, Field, field_validator

from kept_lib.engine.config_loading import ConfigError, load_config


class Predict(BaseModel):
    model_config = ConfigDict(extra="forbid")
    top_k: int = 2  # exemplars per prompt
    limit: int = Field(4, ge=1)

    @field_validator("top_k")
    @classmethod
    def _in_range(cls, v: int) -> int:
        if not 0 <= v <= 5:
            raise ValueError(f"top_k must be in 0..5, got {v}")
        return v


class Encoder(BaseModel):
    model_config = ConfigDict(extra="forbid")
    epochs: int = Field(3, ge=1)


class Whole(BaseModel):
    model_config = ConfigDict(extra="forbid")
    predict: Predict = Field(default_factory=Predict)
    encoder: Encoder = Field(default_factory=Encoder)


@pytest.fixture
def two_files(tmp_path):
    base, extra = tmp_path / "base.yaml", tmp_path / "extra.yaml"
    base.write_text("predict:\n  top_k: 1\nencoder:\n  epochs: 2\n")
    extra.write_text("encoder:\n  epochs: 4\n")
    return base, extra


def _error(*args, **kwargs) -> str:
    with pytest.raises(ConfigError) as e:
        load_config(Whole, *args, **kwargs)
    return str(e.value)


def test_a_misspelt_override_is_blamed_not_the_files(two_files):
    message = _error(two_files, ["predict.topk=2"])
    assert message.startswith("invalid override predict.topk=2: predict.topk:"), message
    assert "did you mean 'predict.top_k'?" in message
    assert not any(str(f) in message for f in two_files)


def test_a_bad_value_in_a_file_names_that_file_only(two_files, tmp_path):
    bad = tmp_path / "bad.yaml"
    bad.write_text("predict:\n  limit: 0\n")
    message = _error([*two_files, bad], ["encoder.epochs=5"])
    assert message.startswith(f"invalid config in {bad}: predict.limit:"), message
    assert str(two_files[0]) not in message and "override" not in message


def test_the_last_input_that_set_a_field_is_the_one_blamed(two_files):
    # base.yaml sets predict.top_k=1 (fine); the override sets it again, to a bad value
    assert "invalid override predict.top_k=9" in _error(two_files, ["predict.top_k=9"])
    # an override that replaces a whole section is what set every field in it
    assert "invalid override predict={limit: 0}" in _error(two_files, ["predict={limit: 0}"])


def test_a_value_the_validator_already_quotes_is_not_repeated():
    message = _error([], ["predict.top_k=-1"])
    assert message.count("-1") == 2, message  # once in the override, once in the validator's own words
    assert "(got -1)" not in message
    assert "(got 0)" in _error([], ["predict.limit=0"])  # pydantic's own message does not quote it: we do


def test_several_bad_fields_each_name_their_own_input(two_files):
    message = _error(two_files, ["encoder.epochs=0", "predict.limit=-3"])
    lines = message.splitlines()[1:]
    assert len(lines) == 2
    assert lines[0].strip().startswith("predict.limit") and lines[0].endswith("(override predict.limit=-3)")
    assert lines[1].strip().startswith("encoder.epochs") and lines[1].endswith("(override encoder.epochs=0)")


def test_a_boolean_for_a_number_is_blamed_on_its_input(two_files, tmp_path):
    flag = tmp_path / "flag.yaml"
    flag.write_text("encoder:\n  epochs: true\n")
    assert _error([*two_files, flag]) == f"invalid config in {flag}: encoder.epochs: expected a number, got true"
    assert _error(two_files, ["predict.limit=false"]).startswith("invalid override predict.limit=false:")
