"""The repositories' grouped queries on both backends, against counts written by hand: the plant list's
counts (one query for all plants), a leaf list's latest observation and count, a scan's place in its
plant's sequence."""

from __future__ import annotations

from datetime import UTC, datetime, timedelta

from service.db.models import Alert, Farm, Leaf, LeafObservation, Plant, Scan
from service.db.repositories import leaves as leaves_repo
from service.db.repositories import plants as plants_repo
from service.db.repositories import scans as scans_repo
from service.db.session import session_scope

T0 = datetime(2026, 3, 2, 8, 0, tzinfo=UTC)


def _scan(farm: Farm, plant: Plant, at: datetime, tag: str) -> Scan:
    return Scan(farm_id=farm.id, plant_id=plant.id, captured_at=at, status="done", stage="done",
                content_sha256=tag.ljust(64, "0"))  # fmt: skip


def _obs(scan: Scan, leaf: Leaf, label: int, length_mm: float) -> LeafObservation:
    return LeafObservation(farm_id=scan.farm_id, plant_id=scan.plant_id, scan_id=scan.id, leaf_id=leaf.id,
                           captured_at=scan.captured_at, label=label, length_mm=length_mm, centroid_mm=[0, 0, 400],
                           method="leafgrow", pipeline_version="test")  # fmt: skip


def _alert(farm: Farm, plant: Plant, key: str, status: str) -> Alert:
    return Alert(farm_id=farm.id, plant_id=plant.id, kind="height_drop", dedupe_key=key, status=status, message="m")


def _seed(url: str) -> dict[str, str]:
    """Farm F: plant A (3 scans, 2 active leaves + 1 inactive + 1 merged, 1 open alert of 3), plant B (no
    scans, nothing), plant C (1 scan, 1 active leaf, 2 open alerts); farm G: plant A2 with scans and leaves."""
    with session_scope(url) as s:
        f, g = Farm(name="F"), Farm(name="G")
        s.add_all([f, g])
        s.flush()
        a, b, c = Plant(farm_id=f.id, code="A"), Plant(farm_id=f.id, code="B"), Plant(farm_id=f.id, code="C")
        a2 = Plant(farm_id=g.id, code="A")
        s.add_all([a, b, c, a2])
        s.flush()
        scans_a = [_scan(f, a, T0 + timedelta(days=7 * k), f"a{k}") for k in range(3)]
        scan_c = _scan(f, c, T0 + timedelta(days=1), "c0")
        scans_g = [_scan(g, a2, T0 + timedelta(days=30 + k), f"g{k}") for k in range(4)]
        s.add_all([*scans_a, scan_c, *scans_g])
        statuses = {"A": ["active", "active", "inactive", "merged"], "C": ["active"], "A2": ["active"] * 5}
        leaves: dict[str, list[Leaf]] = {}
        for plant, name in ((a, "A"), (c, "C"), (a2, "A2")):
            leaves[name] = [Leaf(farm_id=plant.farm_id, plant_id=plant.id, number=i + 1, status=st)
                            for i, st in enumerate(statuses[name])]  # fmt: skip
            s.add_all(leaves[name])
        s.add_all([_alert(f, a, "k1", "open"), _alert(f, a, "k2", "resolved"), _alert(f, a, "k3", "acknowledged"),
                   _alert(f, c, "k4", "open"), _alert(f, c, "k5", "open"), _alert(g, a2, "k6", "open")])  # fmt: skip
        s.flush()
        l1, l2 = leaves["A"][0], leaves["A"][1]
        # L1 seen in all three scans (latest: the third), L2 only in the first
        s.add_all([_obs(scans_a[0], l1, 1, 30.0), _obs(scans_a[2], l1, 2, 50.0), _obs(scans_a[1], l1, 1, 40.0),
                   _obs(scans_a[0], l2, 2, 20.0)])  # fmt: skip
        return {"farm": f.id, "A": a.id, "B": b.id, "C": c.id, "L1": l1.id, "L2": l2.id, "L3": leaves["A"][2].id,
                "scan_a2": scans_a[2].id}  # fmt: skip


def test_the_plant_list_counts_scans_active_leaves_and_open_alerts_per_plant(db_url):
    ids = _seed(db_url)
    with session_scope(db_url) as s:
        rows = plants_repo.with_stats(s, ids["farm"])
        got = {p.code: (st.scan_count, st.leaf_count, st.open_alerts, st.last_scan_at) for p, st in rows}
        assert [p.code for p, _ in rows] == ["A", "B", "C"]  # by code, only farm F's
        assert got == {"A": (3, 2, 1, T0 + timedelta(days=14)), "B": (0, 0, 0, None),
                       "C": (1, 1, 2, T0 + timedelta(days=1))}  # fmt: skip
        (only,) = plants_repo.with_stats(s, ids["farm"], plant_ids=[ids["C"]])
        assert only[0].code == "C" and only[1] == plants_repo.PlantStats(T0 + timedelta(days=1), 1, 1, 2)
        assert [p.code for p, _ in plants_repo.with_stats(s, ids["farm"], code="B")] == ["B"]


def test_leaf_stats_give_each_leaf_its_count_and_latest_observation(db_url):
    ids = _seed(db_url)
    with session_scope(db_url) as s:
        stats = leaves_repo.observation_stats(s, [ids["L1"], ids["L2"], ids["L3"]])
        assert set(stats) == {ids["L1"], ids["L2"]}  # L3 has no observation
        n1, last1 = stats[ids["L1"]]
        n2, last2 = stats[ids["L2"]]
        assert (n1, last1.length_mm, last1.scan_id) == (3, 50.0, ids["scan_a2"])
        assert (n2, last2.length_mm) == (1, 20.0)
        assert leaves_repo.observation_stats(s, []) == {}
        assert [lf.number for lf in leaves_repo.of_plant(s, ids["A"])] == [1, 2, 3]
        assert [lf.number for lf in leaves_repo.of_plant(s, ids["A"], include_merged=True)] == [1, 2, 3, 4]


def test_a_scan_index_counts_the_plants_scans_or_visits_before_it(db_url):
    ids = _seed(db_url)
    with session_scope(db_url) as s:
        assert scans_repo.scan_index(s, ids["A"], T0) == 0
        assert scans_repo.scan_index(s, ids["A"], T0 + timedelta(days=14)) == 2
        assert scans_repo.scan_index(s, ids["A"], T0 + timedelta(days=100)) == 3
        assert scans_repo.latest_scan_index(s, ids["A"]) == 2
        assert scans_repo.latest_scan_index(s, ids["B"]) == -1
        # the three scans a week apart are three visits at any visit length under a week
        assert scans_repo.latest_scan_index(s, ids["A"], visit_minutes=60.0) == 2
