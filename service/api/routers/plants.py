"""Plants: create, list, show, and their scan history."""

from __future__ import annotations

from datetime import timedelta

from fastapi import APIRouter, Query
from sqlalchemy import func, select
from sqlalchemy.exc import IntegrityError

from service.api.deps import Admin, Reader
from service.api.errors import ApiError, not_found
from service.api.routers.scans import scan_out
from service.api.schemas import PlantIn, PlantList, PlantOut, ScanList
from service.db.base import utcnow
from service.db.models import Alert, Leaf, Plant, Scan

router = APIRouter(tags=["plants"])


def get_plant(p: Reader | Admin, plant_id: str) -> Plant:
    plant = p.session.get(Plant, plant_id)
    if plant is None or plant.farm_id != p.farm.id:
        raise not_found("plant")
    return plant


def plant_out(p: Reader, plant: Plant) -> PlantOut:
    s = p.session
    last = s.scalar(select(func.max(Scan.captured_at)).where(Scan.plant_id == plant.id))
    n_scans = s.scalar(select(func.count()).select_from(Scan).where(Scan.plant_id == plant.id)) or 0
    n_leaves = s.scalar(
        select(func.count()).select_from(Leaf).where(Leaf.plant_id == plant.id, Leaf.status == "active")
    ) or 0
    n_alerts = s.scalar(
        select(func.count()).select_from(Alert).where(Alert.plant_id == plant.id, Alert.status == "open")
    ) or 0
    overdue_days = int((p.farm.alert_rules or {}).get("overdue_days", p.uow.state.settings.overdue_scan_days))
    overdue = last is not None and utcnow() - last > timedelta(days=overdue_days)
    return PlantOut(
        id=plant.id, code=plant.code, cultivar=plant.cultivar, location=plant.location,
        planted_at=plant.planted_at, created_at=plant.created_at, last_scan_at=last, scan_count=n_scans,
        leaf_count=n_leaves, open_alerts=n_alerts, overdue=overdue,
    )


@router.post("/plants", status_code=201, response_model=PlantOut, responses={409: {"description": "code taken"}})
def create_plant(body: PlantIn, p: Admin) -> PlantOut:
    plant = Plant(farm_id=p.farm.id, code=body.code, cultivar=body.cultivar, location=body.location,
                  planted_at=body.planted_at)
    p.session.add(plant)
    try:
        p.session.flush()
    except IntegrityError as exc:
        p.session.rollback()
        raise ApiError(409, f"code: a plant with code {body.code!r} already exists", field="code") from exc
    return plant_out(p, plant)


@router.get("/plants", response_model=PlantList)
def list_plants(p: Reader, code: str | None = Query(None, max_length=100)) -> PlantList:
    q = select(Plant).where(Plant.farm_id == p.farm.id).order_by(Plant.code)
    if code:
        q = q.where(Plant.code == code)
    return PlantList(items=[plant_out(p, pl) for pl in p.session.scalars(q)])


@router.get("/plants/{plant_id}", response_model=PlantOut, responses={404: {"description": "not found"}})
def show_plant(plant_id: str, p: Reader) -> PlantOut:
    return plant_out(p, get_plant(p, plant_id))


@router.get("/plants/{plant_id}/scans", response_model=ScanList, responses={404: {"description": "not found"}})
def plant_scans(plant_id: str, p: Reader) -> ScanList:
    plant = get_plant(p, plant_id)
    scans = p.session.scalars(select(Scan).where(Scan.plant_id == plant.id).order_by(Scan.captured_at.desc()))
    return ScanList(items=[scan_out(s, plant.code) for s in scans])
