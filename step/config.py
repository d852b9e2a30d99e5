"""Every tunable number of SIRL in one typed config.

The paper fixes only a2, b2 and c1; everything else is our choice. `docs/parameters.md`
lists each default and the reason for it, so a change here must be mirrored there.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Literal

from pydantic import BaseModel, ConfigDict, Field, ValidationError, field_validator

# A run keeps its SI for every step (reports, tables): a bound keeps a typo in --steps from
# asking for terabytes.
STEPS_MAX = 10**6


class _Strict(BaseModel):
    """Every value of its own type: a JSON `true` is not the integer 1 nor `"0.5"` a number,
    and no number is infinite or NaN."""

    model_config = ConfigDict(extra="forbid", frozen=True, allow_inf_nan=False, strict=True)


class MediumConfig(_Strict):
    """The digital pheromone map (eq. 2 and the three principles)."""

    a1: float = Field(1.0, gt=0, description="added at an agent's cell when it stands in the labeled area")
    b1: float = Field(0.5, gt=0, lt=1, description="multiplies the cell of an agent standing outside it")
    diffusion: float = Field(0.0, ge=0, le=1, description="share of a deposit added to each of the 8 neighbours")
    decay: float = Field(0.3, ge=0, lt=1, description="fraction lost per step at occupied cells")
    initial: float = Field(1.0, ge=0, description="pheromone on every labeled cell at step 0")


SQUARABLE = (1e-150, 1e150)  # sizes whose square is a normal float64


class SensingConfig(_Strict):
    """Attractor selection, eq. 1: C_ij ~ D(d_ij) * eps_j."""

    radius: int = Field(12, ge=1, le=12, description="Chebyshev sensing radius in cells")
    a2: float = Field(1.0, gt=0)
    b2: float = Field(0.0)
    c1: float = Field(0.25, gt=0)

    @field_validator("b2", "c1")
    @classmethod
    def _squares(cls, v: float) -> float:
        """log D(d) = log a2 - (d - b2)**2 / (2 c1**2) must be a number: a c1 of 1e300 gave
        an OverflowError, one of 1e-160 or a b2 of -1e308 silent garbage (no weight finite)."""
        if v != 0 and not SQUARABLE[0] <= abs(v) <= SQUARABLE[1]:
            raise ValueError(f"{v:g}: too far from 1 to be squared ({SQUARABLE[0]:g} to {SQUARABLE[1]:g} in size)")
        return v


class RewardConfig(_Strict):
    """Rewards: eq. 9 for the medium, the exact per-agent share of dSI, Table II for -O."""

    rho1: float = Field(6.0, ge=0, description="scale of the approach reward (eq. 9)")
    si_weight: float = Field(2.0, ge=0, description="weight of the agent's own share of dSI (times N)")
    inside_approach: Literal["always", "arrival"] = Field(
        "arrival",
        description="eq. 9 for an agent in the labeled area: every step, or only the step reaching its attractor",
    )
    move_cost: float = Field(0.1, ge=0, description="subtracted from the reward of every move made")
    a3: float = Field(1.0, description="Table II: reward on entering the shape")
    b3: float = Field(10.0, description="Table II: weight of max(dSI, 0) inside the shape")


Neighbourhood = Literal["moore", "von_neumann", "none"]


class NetConfig(_Strict):
    """Sizes of the Evaluation and Behavior nets (the paper does not give them)."""

    hidden: int = Field(64, ge=4, le=1024)
    layers: int = Field(2, ge=1, le=4)
    offset_scale: float = Field(3.0, gt=0, description="cells per unit of the attractor offset in the nets' input")


class TrainConfig(_Strict):
    """Algorithm 1 and the virtual agent's momentum SGD (eqs. 10-11)."""

    lr: float = Field(0.03, gt=0)
    momentum: float = Field(0.9, ge=0, lt=1)
    gamma: float = Field(0.8, ge=0, le=1, description="discount of the Behavior Module's A2C")
    gamma2: float = Field(0.0, ge=0, le=1, description="discount of the Evaluation target (paper: 0 is best)")
    entropy: float = Field(0.05, ge=0)
    max_grad_norm: float | None = Field(1.0, gt=0, description="the mean gradient is scaled down to this norm")
    t_max: int = Field(30, ge=1, description="longest session, in steps")
    target_period: int = Field(10, ge=1, description="rounds between target-net syncs")
    average_from: float = Field(
        0.7,
        ge=0,
        le=1,
        description=(
            "share of the rounds after which snapshots of the nets are averaged into the deployed nets (SWA); "
            "1: the last nets"
        ),
    )
    average_every: int = Field(10, ge=1, description="rounds between two snapshots of the average")
    rounds: int = Field(1000, ge=1, description="rounds of Algorithm 1 (1000: the bundled checkpoint)")
    runs: int = Field(16, ge=1, description="samples played side by side in one round")


class SirlConfig(_Strict):
    """The whole parameter set of one swarm run."""

    medium: MediumConfig = MediumConfig()
    sensing: SensingConfig = SensingConfig()
    reward: RewardConfig = RewardConfig()
    net: NetConfig = NetConfig()
    train: TrainConfig = TrainConfig()
    steps: int = Field(400, ge=1, le=STEPS_MAX, description="test iterations (Algorithm 2)")

    @classmethod
    def load(cls, path: str | Path | None) -> SirlConfig:
        """Read a JSON config (no path: the defaults); a bad file names itself and the field
        that is wrong."""
        if not path:
            return cls()
        try:
            data = json.loads(Path(path).read_text())
        except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
            raise ConfigError(f"config {path}: {exc}") from exc
        except RecursionError:
            raise ConfigError(f"config {path}: nested too deep to be a config") from None
        try:
            return cls.model_validate(data)
        except ValidationError as exc:  # one line per config, one clause per wrong field
            fields = "; ".join(f"{'.'.join(map(str, e['loc'])) or '(top level)'}: {e['msg']}" for e in exc.errors())
            raise ConfigError(f"config {path}: {fields}") from exc


class ConfigError(ValueError):
    """A config that cannot be used; the message names the file and the field."""
