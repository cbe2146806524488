from pydantic import BaseModel, ConfigDict, Field

from kept_lib.engine.run_config import RunConfig, StoreConfig


class SourceConfig(BaseModel):
    model_config = ConfigDict(extra="forbid")
    n: int = Field(5, ge=1)  # how many numbers
    delay_s: float = Field(0.6, ge=0)  # simulated work


class DoubleConfig(BaseModel):
    model_config = ConfigDict(extra="forbid")
    factor: int = 2  # multiply every number by this
    delay_s: float = Field(0.6, ge=0)


class TotalConfig(BaseModel):
    model_config = ConfigDict(extra="forbid")
    delay_s: float = Field(0.6, ge=0)


class FlakyConfig(BaseModel):
    model_config = ConfigDict(extra="forbid")
    enabled: bool = False  # the stage runs only when switched on
    fail_midway: bool = False  # write one file, then raise


class ToyConfig(BaseModel):
    model_config = ConfigDict(extra="forbid")
    store: StoreConfig = Field(default_factory=StoreConfig)
    run: RunConfig = Field(default_factory=lambda: RunConfig(show_progress=False))
    source: SourceConfig = Field(default_factory=SourceConfig)
    double: DoubleConfig = Field(default_factory=DoubleConfig)
    total: TotalConfig = Field(default_factory=TotalConfig)
    flaky: FlakyConfig = Field(default_factory=FlakyConfig)
