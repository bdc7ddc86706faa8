"""Plants: create, list, show, and their scan history."""

from __future__ import annotations

from fastapi import APIRouter, Query

from service.api.deps import Admin, Principal, Reader
from service.api.errors import ApiError, not_found
from service.api.routers.scans import scan_out
from service.api.schemas import PlantIn, PlantList, PlantOut, ScanList
from service.db.models import Plant
from service.db.repositories import plants as plants_repo
from service.db.repositories import scans as scans_repo
from service.usecases import plants
from service.usecases.plants import CodeTaken, PlantSummary

router = APIRouter(tags=["plants"])


def get_plant(p: Reader | Admin, plant_id: str) -> Plant:
    plant = plants_repo.get(p.session, p.farm.id, plant_id)
    if plant is None:
        raise not_found("plant")
    return plant


def _out(sm: PlantSummary) -> PlantOut:
    plant, st = sm.plant, sm.stats
    return PlantOut(
        id=plant.id, code=plant.code, cultivar=plant.cultivar, location=plant.location,
        planted_at=plant.planted_at, created_at=plant.created_at, last_scan_at=st.last_scan_at,
        scan_count=st.scan_count, leaf_count=st.leaf_count, open_alerts=st.open_alerts, overdue=sm.overdue,
    )  # fmt: skip


def _overdue_default(p: Principal) -> float:
    return p.uow.state.settings.overdue_scan_days


@router.post("/plants", status_code=201, response_model=PlantOut, responses={409: {"description": "code taken"}})
def create_plant(body: PlantIn, p: Admin) -> PlantOut:
    try:
        plant = plants.create(p.session, p.farm, code=body.code, cultivar=body.cultivar, location=body.location,
                              planted_at=body.planted_at)  # fmt: skip
    except CodeTaken as exc:
        raise ApiError(409, f"code: a plant with code {body.code!r} already exists", field="code") from exc
    return _out(plants.summary(p.session, p.farm, plant, default_overdue_days=_overdue_default(p)))


@router.get("/plants", response_model=PlantList)
def list_plants(p: Reader, code: str | None = Query(None, max_length=100)) -> PlantList:
    found = plants.summaries(p.session, p.farm, default_overdue_days=_overdue_default(p), code=code or None)
    return PlantList(items=[_out(sm) for sm in found])


@router.get("/plants/{plant_id}", response_model=PlantOut, responses={404: {"description": "not found"}})
def show_plant(plant_id: str, p: Reader) -> PlantOut:
    plant = get_plant(p, plant_id)
    return _out(plants.summary(p.session, p.farm, plant, default_overdue_days=_overdue_default(p)))


@router.get("/plants/{plant_id}/scans", response_model=ScanList, responses={404: {"description": "not found"}})
def plant_scans(plant_id: str, p: Reader) -> ScanList:
    plant = get_plant(p, plant_id)
    return ScanList(items=[scan_out(s, plant.code) for s in scans_repo.plant_scans(p.session, plant.id)])
