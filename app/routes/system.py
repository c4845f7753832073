"""``/api/config``: what the pages need to know (the viser port, the run statuses)."""

from __future__ import annotations

from fastapi import APIRouter

from app.deps import StateDep
from app.schemas import ConfigOut
from vizloc.run.driver import ACTIVE_STATUSES, FINAL_STATUSES

router = APIRouter(prefix="/api", tags=["system"])


@router.get("/config", response_model=ConfigOut)
def get_config(state: StateDep) -> ConfigOut:
    """The viser port (viser moves to the next free port silently), the data folder and the
    run statuses (active: computing or about to; final: no more steps)."""
    port = None if state.presenter is None else state.presenter.port
    return ConfigOut(
        viser_port=port,
        data_dir=str(state.data_dir),
        active_statuses=list(ACTIVE_STATUSES),
        final_statuses=list(FINAL_STATUSES),
    )
