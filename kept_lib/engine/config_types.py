"""Constrained number types shared by every config class: a bound written once, in the type.

A field's bound is part of its type (``epochs: PositiveFloat = 3.0``), not a hand-written validator, so a
subclass that gives the field another default keeps the bound (a redefinition with ``Field(gt=0)`` would
drop it), and an error names the dotted field and the bound (``ConfigError: invalid override
stage_a.epochs=0: stage_a.epochs: Input should be greater than 0``). A bound of one field only is
``Annotated[int, Field(ge=2, le=100)]`` (or ``Field(..., ge=2)``) at the field itself.
"""

from __future__ import annotations

from typing import Annotated

from pydantic import Field

PositiveInt = Annotated[int, Field(ge=1)]  # a count that cannot be zero (>= 1)
NonNegativeInt = Annotated[int, Field(ge=0)]  # a count or cap where 0 means none / off (>= 0)
PositiveFloat = Annotated[float, Field(gt=0)]  # a rate, scale or duration (> 0)
NonNegativeFloat = Annotated[float, Field(ge=0)]  # a weight, margin or spread (>= 0)
Probability = Annotated[float, Field(ge=0, le=1)]  # a probability or share, 0 and 1 included
Fraction = Annotated[float, Field(ge=0, lt=1)]  # a share that must leave something: 0 <= x < 1 (warm-up, dropout)
