"""Recipe release in the trace DB: versions by digest, qualifications and approvals with who and when, the stage
rules, the migration that adds the tables to an older DB, and `cell recipe qualify --db` / `status` /
`approve` on the command line with the real sample images (a wrong tooth count does not qualify and cannot
be approved)."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
import sqlalchemy as sa
from real_data import REAL

from cell.cli import main
from cell.qualify import Check, ImageResult, Qualification
from cell.recipe import derive_recipe, load_recipe
from cell.recipe_release import (
    ReleaseRefused,
    Stage,
    approve,
    approved_versions,
    format_rules,
    record_qualification,
    register,
    version_of,
    versions,
)
from cell.trace import TraceDB
from cell.trace.engine import make_engine, parse_target, upgrade
from cell.trace.schema import SCHEMA_VERSION

FIXTURES = Path(__file__).parent / "fixtures" / "real"


def _run(passed: bool, recipe) -> Qualification:
    """A qualification run of one close-up, passing or not (the release rules are under test, not the vision)."""
    check = Check("teeth", 15, 15 if passed else 16)
    return Qualification(
        recipe.name, recipe.vision_digest, None, (ImageResult("closeup", "a.png", Path("a.png"), (check,)),)
    )


@pytest.fixture
def db(tmp_path):
    with TraceDB(tmp_path / "t.db", cell_id="c1") as d:
        yield d


def test_a_version_is_released_only_after_it_qualified_and_an_engineer_approved_it(db):
    r = load_recipe("ka-20")
    v1 = register(db, r, by="hmi:anna", t=100.0)
    assert (v1.version, v1.stage) == (1, Stage.DRAFT)
    assert register(db, r, by="someone", t=101.0).version == 1  # same digest: the same version
    with pytest.raises(ReleaseRefused, match="never qualified"):
        approve(db, "ka-20", 1, by="hmi:anna")
    assert record_qualification(db, r, _run(False, r), by="hmi:anna", t=110.0).stage is Stage.FAILED
    with pytest.raises(ReleaseRefused, match=r"did not qualify \(0 of 1 images pass\): closeup image a.png"):
        approve(db, "ka-20", 1, by="hmi:anna")
    assert approved_versions(db, "ka-20") == []
    assert record_qualification(db, r, _run(True, r), by="hmi:anna", t=120.0).stage is Stage.QUALIFIED
    v = approve(db, "ka-20", 1, by="hmi:bert", t=130.0)
    assert v.stage is Stage.APPROVED and (v.approval.by, v.approval.t) == ("hmi:bert", 130.0)
    with pytest.raises(ReleaseRefused, match="already approved .by hmi:bert"):
        approve(db, "ka-20", 1, by="hmi:anna")
    with pytest.raises(ReleaseRefused, match="has no version 7"):
        approve(db, "ka-20", 7, by="hmi:anna")
    (released,) = approved_versions(db, "ka-20")
    assert released.recipe().digest == r.digest

    # a change to the approved recipe is a new version, a draft; the old one stays readable and approved
    changed = derive_recipe(r, ["robot.speed_pct=40"])
    v2 = register(db, changed, by="hmi:anna", t=140.0)
    assert (v2.version, v2.stage) == (2, Stage.DRAFT)
    assert [x.version for x in approved_versions(db, "ka-20")] == [1]
    old = version_of(db, r)
    assert old.recipe().robot.speed_pct == r.robot.speed_pct and old.stage is Stage.APPROVED


def test_a_db_of_recipe_versions_only_is_opened_as_its_cell_without_naming_it(tmp_path, capsys):
    r = load_recipe("ka-20")
    with TraceDB(tmp_path / "q.db", cell_id="c1") as d:  # what `cell recipe qualify --db --cell c1` leaves
        record_qualification(d, r, _run(True, r), by="hmi:anna", t=100.0)
    with TraceDB(tmp_path / "q.db", readonly=True) as d:
        assert d.cell_id == "c1" and [v.label for v in versions(d)] == ["ka-20 v1"]
    assert main(["recipe", "status", "--db", str(tmp_path / "q.db")]) == 0
    assert "ka-20 v1" in capsys.readouterr().out


def test_lots_are_listed_under_the_version_they_ran(db):
    r = load_recipe("ka-20")
    register(db, r, by="x")
    db.start_lot("L1", recipe_name=r.name, recipe_digest=r.digest)
    db.start_lot("L2", recipe_name=r.name, recipe_digest="0" * 64)  # another digest: not this version
    (v,) = versions(db, "ka-20")
    assert v.lots == ("L1",)


def test_a_failed_write_leaves_nothing(db, monkeypatch):
    """The version and its qualification are one transaction: a failure after the version row leaves neither."""
    import cell.recipe_release as release

    r = load_recipe("ka-20")

    def broken(*_a, **_k):
        raise RuntimeError("the disk is full")

    monkeypatch.setattr(release, "_event", broken)
    with pytest.raises(RuntimeError):
        record_qualification(db, r, _run(True, r), by="x")
    assert versions(db) == []


def test_the_migration_adds_the_recipe_tables_to_a_schema_5_db(tmp_path):
    path = tmp_path / "old.db"
    engine = make_engine(parse_target(path))
    with engine.connect() as conn, conn.begin():
        upgrade(conn, cell_id="c1", target="0005")
        assert "recipe_versions" not in sa.inspect(conn).get_table_names()
    engine.dispose()
    with TraceDB(path, cell_id="c1") as db:  # the cell's own file: migrated when opened for writing
        assert db.schema_version == SCHEMA_VERSION == 8
        assert register(db, load_recipe("ka-20"), by="x").version == 1


def test_the_stage_rules_print_as_a_table():
    lines = format_rules().splitlines()
    assert lines[0].endswith("-> approved") and lines[-1].endswith("-> draft") and len(lines) == len(Stage)


@pytest.mark.skipif(not (REAL / "closeup").is_dir(), reason=f"needs the real images in {REAL}")
def test_cli_qualify_status_approve_and_a_wrong_tooth_count_refused(tmp_path, capsys):
    db = str(tmp_path / "cell.db")
    common = ["--feeder", str(REAL / "feeder"), "--labels", str(FIXTURES / "feeder_labels.csv")]
    common += ["--closeup", str(REAL / "closeup"), "--closeup-labels", str(FIXTURES / "closeup_labels.csv")]
    wrong = tmp_path / "ka-real-16.yaml"
    assert (
        main(["recipe", "new", "--from", "ka-real", "--set", "geometry.tooth_count=16", "--set",
              "geometry.notch_positions_deg=[60, 180]", "-o", str(wrong)]) == 0
    )  # fmt: skip
    # the wrong tooth count: the close-up's 15 teeth make it a defect, the label says ok
    assert main(["recipe", "qualify", str(wrong), *common, "--db", db, "--cell", "c1", "--by", "anna"]) == 1
    capsys.readouterr()
    assert main(["recipe", "approve", str(wrong), "--db", db, "--cell", "c1", "--by", "anna"]) == 1
    err = capsys.readouterr().err
    assert (
        "refused: ka-real v1 did not qualify (2 of 3 images pass): closeup image VisionDemo_sw_closeup.png"
        in err
    )
    assert "verdict defect (label ok)" in err

    assert main(["recipe", "qualify", "ka-real", *common, "--db", db, "--cell", "c1", "--json"]) == 0
    assert json.loads(capsys.readouterr().out)["stage"] == "qualified"  # ka-real v2: another digest
    assert main(["recipe", "approve", "ka-real", "--db", db, "--cell", "c1", "--by", "bert"]) == 0
    assert "approved ka-real v2" in capsys.readouterr().out
    assert main(["recipe", "status", "ka-real", "--db", db, "--cell", "c1", "--json"]) == 0
    got = {v["version"]: v for v in json.loads(capsys.readouterr().out)["versions"]}
    assert got[1]["stage"] == "failed qualification" and got[1]["approved_by"] is None
    assert got[2]["stage"] == "approved" and got[2]["approved_by"] == "bert" and got[2]["t_approved"] > 0
    assert main(["recipe", "approve", "ka-20", "--db", db, "--cell", "c1"]) == 2  # never qualified: bad input
    assert "is not in" in capsys.readouterr().err
