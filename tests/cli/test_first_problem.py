"""`labflow.errors.first_problem`: every plugin's one-line message for a bad parameter."""

import pytest
from pydantic import BaseModel, ValidationError, field_validator

from labflow.errors import first_problem


class Inner(BaseModel):
    width_mm: float


class Outer(BaseModel):
    inner: Inner
    k: int = 3

    @field_validator("k")
    @classmethod
    def _positive(cls, k: int) -> int:
        if k < 1:
            raise ValueError("k must be at least 1")
        return k


def _error(**data) -> ValidationError:
    with pytest.raises(ValidationError) as caught:
        Outer.model_validate(data)
    return caught.value


def test_a_nested_field_is_named_by_its_dotted_path():
    line = first_problem(_error(inner={"width_mm": "wide"}))
    assert line.startswith("inner.width_mm: ") and "\n" not in line


def test_a_validators_message_loses_pydantics_prefix():
    assert first_problem(_error(inner={"width_mm": 1}, k=0)) == "k: k must be at least 1"


def test_an_empty_path_takes_the_callers_word():
    with pytest.raises(ValidationError) as caught:
        Inner.model_validate(["not", "a", "mapping"])
    assert first_problem(caught.value, where="options").startswith("options: ")


def test_any_other_error_gives_its_first_line():
    assert first_problem(ValueError("bad value\nsecond line")) == "bad value"
    assert first_problem(KeyError()) == "KeyError"
