"""The scan -> identify -> plan -> mill -> rescan loop (the paper's Fig. 2), with adaptive
compensation of the robot's under-cut."""

from __future__ import annotations

from pydantic import BaseModel, ConfigDict, Field


class LoopParams(BaseModel):
    """Parameters of the repair loop. Lengths mm."""

    model_config = ConfigDict(extra="forbid")

    tolerance_mm: float = Field(0.1, gt=0, le=5, description="stop when no excess above the nominal surface exceeds this, mm")
    max_iterations: int = Field(6, ge=1, le=50, description="pass budget: mill/rescan iterations at most")
    stock_resolution_mm: float = Field(0.1, gt=0, le=0.1, description="pitch of the simulated stock's height field (arc and axial), mm")
    rescan_mesh_step_mm: float = Field(0.3, gt=0, le=5, description="pitch of the stock mesh the simulated scanner rescans, mm")
    compensation: bool = Field(True, description="correct each line's depth by the under-cut measured on the rescan")
    compensation_gain: float = Field(0.9, gt=0, le=1, description="share of the measured under-cut added to the next command")
    finish_margin_mm: float = Field(0.04, ge=0, description="the finishing command aims this far above the nominal surface, never below it")
