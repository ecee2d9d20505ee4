"""GET /api/stats/hits: hit statistics (all balls, the last N, the recent events)."""

from __future__ import annotations

from fastapi import APIRouter

from app.routes.deps import SupervisorDep
from app.schemas import HitStatsResponse

router = APIRouter(prefix="/api/stats", tags=["stats"])


@router.get("/hits", response_model=HitStatsResponse)
def hits(sup: SupervisorDep) -> dict:
    return sup.hits.summary()
