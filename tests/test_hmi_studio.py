"""The HMI's Recipes area over HTTP, as a client outside the cell: only an engineer sees or changes it (and
commands nothing), the check as typed names the broken rule at its field, a bad save writes nothing, a new
recipe and each change are versions in the trace DB, a qualification on the sample images and the approval
are traced with who and when; an image upload is streamed with its own limit, checked and kept with the draft,
and the washers of a rendered feeder image are labelled by clicks in the training's CSV."""

from __future__ import annotations

import json
import re
import shutil
import struct
import urllib.error
import urllib.parse
import urllib.request
from http.cookiejar import CookieJar
from pathlib import Path

import numpy as np
import pytest
from real_data import REAL
from served_cell import served_cell

from cell.recipe import RECIPES_DIR, load_recipe
from cell.recipe_release import Stage, approved_versions, versions
from cell.servers import Listen
from cell.trace import TraceDB

FIXTURES = Path(__file__).parent / "fixtures" / "real"
DRAFT_CAP = 4  # images per draft on the cell under test (hmi.max_draft_images)


class Client:
    """A browser-less user of the HMI: a cookie jar, the session's CSRF token read from the pages."""

    def __init__(self, base: str) -> None:
        self.base = base.rstrip("/")
        self.opener = urllib.request.build_opener(urllib.request.HTTPCookieProcessor(CookieJar()))
        self.csrf = None

    def request(self, method: str, path: str, form: dict | None = None, *, js: bool = False, timeout_s=20.0):
        data = urllib.parse.urlencode(form).encode() if form is not None else None
        req = urllib.request.Request(self.base + path, data=data, method=method)
        if js:
            req.add_header("X-Requested-With", "hmi")
        try:
            with self.opener.open(req, timeout=timeout_s) as r:
                status, url, body = r.status, r.url, r.read().decode()
        except urllib.error.HTTPError as e:
            status, url, body = e.code, e.url, e.read().decode()
        token = re.search(r'name="csrf" value="([^"]+)"', body)
        if token:
            self.csrf = token.group(1)
        return status, urllib.parse.unquote(url), body

    def login(self, user: str) -> None:
        status, url, _ = self.request("POST", "/login", {"user": user, "password": user})
        assert status == 200 and not url.endswith("/login"), (status, url)
        self.request("GET", "/")

    def post(self, path: str, form: dict | None = None, **kw):
        return self.request("POST", path, {"csrf": self.csrf, **(form or {})}, **kw)


@pytest.fixture(scope="module")
def studio(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("studio")
    recipes, samples = tmp / "recipes", tmp / "samples"
    recipes.mkdir()
    for name in ("ka-20", "ka-real"):
        shutil.copy(RECIPES_DIR / f"{name}.yaml", recipes)
    # the sample images of ka-21: the lab washer's (ka-21 is derived from ka-real below)
    (samples / "ka-21").mkdir(parents=True)
    for kind in ("feeder", "closeup"):
        (samples / "ka-21" / kind).symlink_to(REAL / kind)
        shutil.copy(FIXTURES / f"{kind}_labels.csv", samples / "ka-21")
    hmi = {"recipes_dir": str(recipes), "samples_dir": str(samples), "max_draft_images": DRAFT_CAP}
    quick = {"model": {"train_synthetic_images": 6}}  # the Recipes area is under test, not the classifier
    with served_cell(tmp, Listen(hmi="127.0.0.1:0"), autostart=False, sections={"hmi": hmi} | quick) as cell:
        yield cell, recipes, tmp / "cell.db"


def _db(path: Path) -> TraceDB:
    return TraceDB(path, readonly=True, cell_id="sim")


def test_only_an_engineer_sees_the_recipes_and_an_engineer_commands_nothing(studio):
    cell, _recipes, _db_path = studio
    for user in ("operator", "viewer"):
        c = Client(cell.urls["hmi"])
        c.login(user)
        status, _, body = c.request("GET", "/recipes")
        assert status == 403 and "the Recipes area is for engineers" in body
        status, _, body = c.post("/recipes/new", {"base": "ka-20", "name": "ka-99"}, js=True)
        assert status == 403 and f"{user} is {user}: recipes are changed by an engineer" in body
        status, _, body = c.request("GET", "/")
        assert 'href="/recipes"' not in body
    e = Client(cell.urls["hmi"])
    e.login("engineer")
    status, _, body = e.request("GET", "/")
    assert 'id="nav-recipes"' in body
    status, _, body = e.post("/command", {"cmd": "reset"}, js=True)
    assert status == 403 and "the cell is commanded by an operator" in body
    status, _, body = e.request("GET", "/recipes")
    assert status == 200 and 'id="recipe-ka-20"' in body and "not a version yet" in body
    assert e.request("GET", "/recipes/..%2F..%2Fetc")[0] == 404


def test_the_form_is_checked_as_typed_with_the_rule_at_its_field(studio):
    cell, recipes, db_path = studio
    e = Client(cell.urls["hmi"])
    e.login("engineer")
    status, _, page = e.request("GET", "/recipes/ka-20")
    assert status == 200
    for section in ("geometry", "vision-feeder-polar", "feeder-strategy", "robot", "pallet"):
        assert f'id="group-{section}"' in page
    assert 'name="geometry.od_mm" value="20.0"' in page and 'name="feeder.strategy.3.when"' in page
    status, _, body = e.post(
        "/recipes/ka-20/check", {"geometry.od_mm": "21.5", "robot.speed_pct": "200"}, js=True
    )
    reply = json.loads(body)
    assert status == 200 and not reply["ok"]
    assert reply["errors"]["robot.speed_pct"].startswith("robot.speed_pct = 200: must be <= 100")
    status, _, body = e.post(
        "/recipes/ka-20/check", {"geometry.od_mm": "21.5", "geometry.root_d_mm": "18.9"}, js=True
    )
    assert json.loads(body) == {"ok": True, "errors": {}}
    # without the form token: refused
    status, _, body = e.request("POST", "/recipes/ka-20/check", {"geometry.od_mm": "21"}, js=True)
    assert status == 403 and "form token" in body
    # from another site, with the token: refused (the HMI's same-origin rule)
    req = urllib.request.Request(
        e.base + "/recipes/new",
        data=urllib.parse.urlencode({"csrf": e.csrf, "base": "ka-20", "name": "ka-evil"}).encode(),
        headers={"Origin": "http://evil.example", "X-Requested-With": "hmi"},
    )
    with pytest.raises(urllib.error.HTTPError) as refused:
        e.opener.open(req, timeout=20)
    assert refused.value.code == 403 and not (recipes / "ka-evil.yaml").exists()

    # a bad save: 400, the rule at the field, nothing written
    before = (recipes / "ka-20.yaml").read_bytes()
    status, _, page = e.post("/recipes/ka-20/save", {"geometry.od_mm": "21.5"})
    assert status == 400 and "nothing was written" in page
    assert re.search(
        r'data-for="geometry.tooth_length_mm">geometry.tooth_length_mm = 1.3: must be \(od_mm', page
    )
    assert 'name="geometry.od_mm" value="21.5"' in page  # the form as typed
    assert (recipes / "ka-20.yaml").read_bytes() == before
    with _db(db_path) as db:
        assert versions(db, "ka-20") == []


@pytest.mark.slow  # a recipe drafted, qualified on images and approved through the HMI: about 2 s
def test_new_recipe_change_qualify_approve(studio):
    cell, recipes, db_path = studio
    e = Client(cell.urls["hmi"])
    e.login("engineer")
    status, url, page = e.post("/recipes/new", {"base": "ka-real", "name": "KA 21"})
    assert url.endswith(
        "/recipes?msg=refused: name = 'KA 21': must match ^[a-z0-9][a-z0-9-]*$ (lower case, digits and '-')"
    )
    assert not (recipes / "KA 21.yaml").exists()
    status, url, page = e.post("/recipes/new", {"base": "ka-real", "name": "ka-21"})
    assert status == 200 and url.endswith(
        "/recipes/ka-21?msg=created ka-21 v1 from ka-real: measure, edit, qualify, approve"
    )
    assert load_recipe(recipes / "ka-21.yaml").name == "ka-21"
    assert e.post("/recipes/new", {"base": "ka-real", "name": "ka-21"})[1].endswith(
        "exists already; open it to change it"
    )

    # not qualified: cannot be approved, and the page says why
    assert "not yet: ka-21 v1 was never qualified" in page
    status, url, page = e.post("/recipes/ka-21/approve", {"version": "1"})
    assert "msg=refused: ka-21 v1 was never qualified" in url

    # a wrong tooth count does not qualify; what to do is said
    _, url, page = e.post(
        "/recipes/ka-21/save", {"geometry.tooth_count": "16", "geometry.notch_positions_deg": "[60, 180]"}
    )
    assert "saved ka-21 v2" in url
    _, url, page = e.post("/recipes/ka-21/qualify")
    assert "ka-21 v2 does NOT qualify" in url and "(2 of 3 images pass)" in url
    assert "check geometry.tooth_count, pitch_deg and the notches" in page or "compare the geometry" in page
    _, url, page = e.post("/recipes/ka-21/approve", {"version": "2"})
    assert (
        "refused: ka-21 v2 did not qualify (2 of 3 images pass): closeup image VisionDemo_sw_closeup.png"
        in url
    )

    # back to the lab washer's teeth: the digest of v1, so v1 again; it qualifies and is approved
    _, url, page = e.post(
        "/recipes/ka-21/save",
        {"geometry.tooth_count": "15", "geometry.notch_positions_deg": "[60, 180, 300]"},
    )
    assert "saved ka-21 v1" in url
    _, url, page = e.post("/recipes/ka-21/qualify")
    assert "ka-21 v1 qualifies: an engineer may approve it (3 of 3 images pass)" in url
    _, url, page = e.post("/recipes/ka-21/approve", {"version": "1"})
    assert url.endswith("approved ka-21 v1 for production") and "approved by hmi:engineer" in page
    status, _, old = e.request("GET", "/recipes/ka-21/v/2")
    assert status == 200 and "tooth_count: 16" in old and "failed qualification" in old
    with _db(db_path) as db:
        (v,) = approved_versions(db, "ka-21")
        assert (v.version, v.approval.by) == (1, "hmi:engineer")
        assert {x.version: x.stage for x in versions(db, "ka-21")} == {1: Stage.APPROVED, 2: Stage.FAILED}
    _, _, listing = e.request("GET", "/recipes")
    assert re.search(
        r'id="recipe-ka-21".*v1</a>&nbsp;<span class="stage stage-approved">approved', listing, re.S
    )


def test_the_geometry_measured_from_a_close_up_is_proposed_in_the_form(studio):
    cell, recipes, db_path = studio
    e = Client(cell.urls["hmi"])
    e.login("engineer")
    e.post("/recipes/new", {"base": "ka-20", "name": "ka-lab"})
    sample = "VisionDemo_sw_closeup.png"
    assert e.post("/recipes/ka-lab/measure", {"closeup": sample, "px_per_mm": "29.6"})[1].endswith(
        f"refused: no close-up '{sample}' to measure"
    )  # ka-lab has no sample images; ka-21 has the lab washer's
    e.post("/recipes/new", {"base": "ka-20", "name": "ka-21m"})
    (Path(cell.session.cfg.hmi.samples_dir) / "ka-21m").symlink_to(
        Path(cell.session.cfg.hmi.samples_dir) / "ka-21"
    )
    _, _, page = e.request("GET", "/recipes/ka-21m")
    assert f'<option value="{sample}"' in page
    before = (recipes / "ka-21m.yaml").read_bytes()
    status, url, page = e.post("/recipes/ka-21m/measure", {"closeup": sample, "px_per_mm": "abc"})
    assert "refused: px_per_mm = 'abc': must be a number > 0" in url
    status, _, page = e.post("/recipes/ka-21m/measure", {"closeup": sample, "px_per_mm": "29.6"})
    assert (
        status == 200
        and "geometry proposed from VisionDemo_sw_closeup.png at 29.6 px/mm: review it, then save" in page
    )
    assert 'name="geometry.tooth_count" value="15"' in page and 'value="[60, 180, 300]"' in page
    assert re.search(r'name="geometry.od_mm" value="19\.\d+"', page) and 'id="measured"' in page
    assert (recipes / "ka-21m.yaml").read_bytes() == before  # nothing written until saved
    form = dict(re.findall(r'<input name="(geometry\.[^"]+)" value="([^"]*)"', page))
    _, url, _ = e.post("/recipes/ka-21m/save", form)
    assert "saved ka-21m v2" in url and load_recipe(recipes / "ka-21m.yaml").geometry.tooth_count == 15


@pytest.mark.slow  # a training on rendered scenes: about 5 s of CPU
def test_training_on_rendered_scenes_shows_the_table_and_what_to_do(studio):
    cell, recipes, _db_path = studio
    e = Client(cell.urls["hmi"])
    e.login("engineer")
    e.request("GET", "/recipes/ka-20")
    assert (
        "refused: images = '1': must be a whole number 2..64"
        in e.post("/recipes/ka-20/train", {"images": "1"})[1]
    )
    status, _, page = e.post("/recipes/ka-20/train", {"images": "3"}, timeout_s=180)
    assert (
        status == 200 and 'id="training"' in page and "Table I on" in page
    )  # the comparison of `vision train`
    if "No classifier qualifies" in page:  # 3 scenes seldom do: the page says what to do, nothing is saved
        assert (
            "no classifier qualifies on 3 rendered scenes: nothing saved" in page
            and "Render more scenes" in page
        )
        assert not (recipes / "models").exists()
    else:  # a model that qualified is saved and proposed in the form (written when the recipe is saved)
        (model,) = (recipes / "models").iterdir()
        assert f'name="vision.orientation.model" value="models/{model.name}"' in page


# ---------------------------------------------------------------------------------- sample images


def _closeup_png(px_per_mm: float = 30.0) -> bytes:
    """A close-up of the lab washer rendered by the simulator, as a camera would give it (a PNG of ~1 MB)."""
    import numpy as np

    from cell.assemble import washer_geometry
    from sim_adapters.render import render_closeup
    from vision.imageio import encode_image

    geometry = washer_geometry(load_recipe("ka-real").geometry)
    image, _ = render_closeup(geometry, px_per_mm=px_per_mm, rng=np.random.default_rng(3), size_rc=(700, 900))
    return encode_image(image, ".png")


def _upload(c: Client, path: str, data: bytes, *, csrf: bool = True, timeout_s: float = 20.0):
    req = urllib.request.Request(c.base + path, data=data, method="POST")
    req.add_header("X-Requested-With", "hmi")
    if csrf:
        req.add_header("X-CSRF-Token", c.csrf)
    try:
        with c.opener.open(req, timeout=timeout_s) as r:
            return r.status, json.loads(r.read())
    except urllib.error.HTTPError as e:
        return e.code, json.loads(e.read())


def _raw_post(base: str, path: str, headers: dict, chunks) -> int:
    """A POST whose body streams as ``chunks`` (chunked when no Content-Length is given): the status, read
    once the server answers (a refused upload is answered before the body ends)."""
    import http.client

    host, port = urllib.parse.urlsplit(base).netloc.split(":")
    conn = http.client.HTTPConnection(host, int(port), timeout=20)
    conn.putrequest("POST", path, skip_host=True, skip_accept_encoding=True)
    for k, v in headers.items():
        conn.putheader(k, v)
    conn.endheaders()
    try:
        for chunk in chunks:
            conn.send(chunk)
    except (BrokenPipeError, ConnectionResetError):
        pass  # the server answered and closed: read its answer
    status = conn.getresponse().status
    conn.close()
    return status


def _new_draft(cell, name: str, base: str = "ka-20") -> tuple[Client, Path]:
    """An engineer's client on the page of a new recipe ``name`` (from ``base``), and its sample folder."""
    e = Client(cell.urls["hmi"])
    e.login("engineer")
    e.post("/recipes/new", {"base": base, "name": name})
    e.request("GET", f"/recipes/{name}")
    return e, Path(cell.session.cfg.hmi.samples_dir) / name


def test_an_image_upload_is_streamed_checked_and_kept_with_the_draft(studio):
    from cell.qualify import CLOSEUP_COLUMNS, read_labels

    cell, recipes, _db_path = studio
    e, folder = _new_draft(cell, "ka-up")
    up = "/recipes/ka-up/upload/closeup?file=lab.png&px_per_mm=30&verdict=ok"
    png = _closeup_png()
    assert len(png) > 16 * 1024  # over the HMI's body limit for every other route
    assert _upload(e, up, png, csrf=False) == (
        403,
        {"ok": False, "message": "refused: stale or missing form token; reload the page"},
    )
    status, reply = _upload(e, up.replace("px_per_mm=30", "px_per_mm=x"), png)
    assert status == 400 and reply["message"] == "refused: px_per_mm = 'x': must be a number > 0"
    status, reply = _upload(e, up, b"GIF89a" + b"\0" * 100)
    assert (
        status == 400
        and "lab.png: not a readable image (PNG, JPEG, TIFF, BMP, PGM/PPM); nothing kept" in reply["message"]
    )
    import numpy as np

    from vision.imageio import encode_image

    status, reply = _upload(e, up, encode_image(np.zeros((20, 30), np.uint8), ".png"))
    assert status == 400 and "lab.png: 30 x 20 px: each side must be 64..8192 px" in reply["message"]
    assert not folder.joinpath("closeup").exists() or not any(folder.joinpath("closeup").iterdir())

    # over the limit: refused from the Content-Length, and while streaming without one; nothing kept
    headers = {"Host": urllib.parse.urlsplit(e.base).netloc, "X-CSRF-Token": e.csrf, "Cookie": _cookie(e)}
    big = 8 * 1024 * 1024 + 1
    assert _raw_post(e.base, up, headers | {"Content-Length": str(big)}, ()) == 413
    chunk = b"\0" * 65536
    streamed = (f"{len(chunk):x}\r\n".encode() + chunk + b"\r\n" for _ in range(big // len(chunk) + 2))
    assert _raw_post(e.base, up, headers | {"Transfer-Encoding": "chunked"}, streamed) == 413
    assert not any(folder.joinpath("closeup").iterdir())  # not even the spool file
    # every other route keeps its 16 KB
    assert _raw_post(e.base, "/recipes/ka-up/check", headers | {"Content-Length": str(17 * 1024)}, ()) == 413

    status, reply = _upload(e, up, png)
    assert status == 200 and reply["message"].startswith(
        "uploaded lab.png (900 x 700 px, a good part at 30.0 px/mm)"
    )
    assert [p.name for p in folder.joinpath("closeup").iterdir()] == ["lab.png"]
    labels = read_labels(folder / "closeup_labels.csv", CLOSEUP_COLUMNS, "teeth")  # qualify's own reader
    assert labels == {"lab.png": {"teeth": None, "notches": None, "verdict": "ok", "px_per_mm": 30.0}}
    assert (
        _upload(e, up, png)[1]["message"] == "refused: lab.png exists already in closeup/: give another name"
    )
    _, _, page = e.request("GET", "/recipes/ka-up")
    assert '<option value="lab.png"' in page  # offered to Measure
    # the lab washer's shared images (a link) are read, never written
    status, reply = _upload(e, "/recipes/ka-21/upload/closeup?file=x.png&px_per_mm=30", png)
    assert status in (404, 409)
    assert not (REAL / "closeup" / "x.png").exists()
    assert recipes.joinpath("ka-up.yaml").is_file() and not any(recipes.glob("*.png"))


def test_a_draft_keeps_so_many_images_and_an_engineer_deletes_one_with_its_labels(studio):
    import numpy as np

    from cell.qualify import CLOSEUP_COLUMNS, FEEDER_COLUMNS, read_labels
    from vision.imageio import encode_image

    cell, _recipes, _db_path = studio
    e, folder = _new_draft(cell, "ka-cap")
    small = encode_image(np.full((64, 80), 200, np.uint8), ".png")
    for k in range(DRAFT_CAP - 1):
        assert _upload(e, f"/recipes/ka-cap/upload/closeup?file=c{k}.png&px_per_mm=30", small)[0] == 200
    assert _upload(e, "/recipes/ka-cap/upload/feeder?file=f.png", small)[0] == 200
    # full: an upload and a rendering are refused, saying so; nothing kept
    status, reply = _upload(e, "/recipes/ka-cap/upload/closeup?file=c9.png&px_per_mm=30", small)
    assert (status, reply["message"]) == (
        409,
        f"refused: ka-cap keeps {DRAFT_CAP} images and may keep {DRAFT_CAP} (hmi.max_draft_images); "
        "delete some first",
    )
    _, url, page = e.post("/recipes/ka-cap/render", {"feeder_images": "1"})
    assert f"refused: cap: ka-cap keeps {DRAFT_CAP} images" in url
    assert sorted(p.name for p in folder.rglob("*.png")) == ["c0.png", "c1.png", "c2.png", "f.png"]
    assert f"the draft keeps {DRAFT_CAP} of {DRAFT_CAP} images" in page
    # delete: a POST with the form token, an image of this draft only, its label rows with it
    status, _, body = e.request("POST", "/recipes/ka-cap/images/delete", {"image": "closeup/c0.png"}, js=True)
    assert status == 403 and "form token" in body and (folder / "closeup" / "c0.png").is_file()
    for bad in ("closeup/../../ka-20.yaml", "feeder/c0.png", ""):
        _, url, _ = e.post("/recipes/ka-cap/images/delete", {"image": bad})
        assert f"refused: no image {bad!r} of recipe ka-cap to delete" in url
    v = Client(cell.urls["hmi"])
    v.login("operator")
    status, _, body = v.post("/recipes/ka-cap/images/delete", {"image": "closeup/c0.png"}, js=True)
    assert status == 403 and (folder / "closeup" / "c0.png").is_file()
    assert "f.png" in read_labels(folder / "feeder_labels.csv", FEEDER_COLUMNS, "washers")
    _, url, page = e.post("/recipes/ka-cap/images/delete", {"image": "feeder/f.png"})
    assert "deleted feeder/f.png and its labels; the draft keeps 3 of 4 images" in url
    assert not (folder / "feeder" / "f.png").exists()
    assert "f.png" not in read_labels(folder / "feeder_labels.csv", FEEDER_COLUMNS, "washers")
    e.post("/recipes/ka-cap/images/delete", {"image": "closeup/c0.png"})
    labels = read_labels(folder / "closeup_labels.csv", CLOSEUP_COLUMNS, "teeth")
    assert sorted(labels) == ["c1.png", "c2.png"] and not (folder / "closeup" / "c0.png").exists()
    # room again
    assert _upload(e, "/recipes/ka-cap/upload/closeup?file=c9.png&px_per_mm=30", small)[0] == 200
    # the shared images of a link are never deleted
    _, url, _ = e.post("/recipes/ka-21/images/delete", {"image": "closeup/VisionDemo_sw_closeup.png"})
    assert "is a link to shared images: read, never written" in url
    assert (REAL / "closeup" / "VisionDemo_sw_closeup.png").is_file()


def test_the_preview_identifies_a_feeder_image_with_the_recipe_as_typed(studio):
    import cv2
    import numpy as np

    cell, _recipes, _db_path = studio
    e, folder = _new_draft(cell, "ka-prev", base="ka-real")
    folder.symlink_to(folder.parent / "ka-21")  # the lab washer's feeder images
    _, _, page = e.request("GET", "/recipes/ka-prev")
    assert 'id="preview-img"' in page and 'src="/recipes/ka-prev/preview.png?image=' in page

    def preview(**fields):
        query = urllib.parse.urlencode({"image": "VisionDemo_sw_on_feeder.png", **fields})
        req = urllib.request.Request(f"{e.base}/recipes/ka-prev/preview.png?{query}")
        try:
            with e.opener.open(req, timeout=20) as r:
                return r.status, r.headers, r.read()
        except urllib.error.HTTPError as err:
            return err.code, err.headers, err.read()

    status, headers, png = preview()
    image = cv2.imdecode(np.frombuffer(png, np.uint8), cv2.IMREAD_COLOR)
    assert status == 200 and headers["Content-Type"] == "image/png" and headers["Cache-Control"] == "no-store"
    assert image.shape[:2] == cv2.imread(str(REAL / "feeder" / "VisionDemo_sw_on_feeder.png")).shape[:2]
    labels = (FIXTURES / "feeder_labels.csv").read_text()
    assert "VisionDemo_sw_on_feeder.png,4,4," in labels  # 4 washers, all pickable: as the preview finds them
    assert (headers["X-Washers-Found"], headers["X-Washers-Pickable"]) == ("4", "4")
    # a size window too small for the washers, as typed: none found, the window drawn as typed
    status, headers, narrow = preview(**{"vision.feeder.size_px": "[10, 20]"})
    assert status == 200 and headers["X-Size-Window-Px"] == "10.0..20.0" and headers["X-Washers-Found"] == "0"
    assert narrow != png
    # a broken rule: no preview, the rule named
    status, _, body = preview(**{"vision.feeder.size_tol_frac": "0.9"})
    assert status == 400 and "vision.feeder.size_tol_frac = 0.9: must be < 0.5" in body.decode()
    for path in ("/recipes/ka-prev/preview.png?image=nope.png", "/recipes/../preview.png?image=x.png"):
        assert e.request("GET", path)[0] == 404
    op = Client(cell.urls["hmi"])
    op.login("operator")
    assert op.request("GET", "/recipes/ka-prev/preview.png?image=VisionDemo_sw_on_feeder.png")[0] == 403


def test_the_draft_cap_counts_images_and_bytes():
    from cell.hmi.studio_images import DraftCap

    cap = DraftCap(images=3, bytes=10 * 1024 * 1024)
    assert cap.refusal("ka-x", (2, 0), (1, 5)) is None
    assert cap.refusal("ka-x", (1, 0), (3, 5)) == (
        "ka-x keeps 1 images and may keep 3 (hmi.max_draft_images): 2 more fit; delete some first"
    )
    assert cap.refusal("ka-x", (1, 9 * 1024 * 1024), (1, 2 * 1024 * 1024)) == (
        "ka-x's images take 9.0 MiB; 2.0 MiB more would pass the 10.0 MiB it may keep (hmi.max_draft_mib); "
        "delete some first"
    )


def _cookie(c: Client) -> str:
    """The session cookie of ``c``, for a request sent without its opener."""
    jars = [h.cookiejar for h in c.opener.handlers if hasattr(h, "cookiejar")]
    return "; ".join(f"{k.name}={k.value}" for jar in jars for k in jar)


def _engineers_draft(cell, name: str) -> tuple[Client, Path]:
    """An engineer logged in, with a new draft ``name`` of ka-real; (their client, the draft's sample folder)."""
    e = Client(cell.urls["hmi"])
    e.login("engineer")
    e.post("/recipes/new", {"base": "ka-real", "name": name})
    return e, Path(cell.session.cfg.hmi.samples_dir) / name


@pytest.mark.slow  # a rendered feeder scene and its identification: a few s
def test_rendered_feeder_images_are_labelled_by_clicks_in_the_training_format(studio):
    from cell.feeder_labels import POINTS_CSV, read_points
    from cell.qualify import FEEDER_COLUMNS, read_labels

    cell, _recipes, _db_path = studio
    e, folder = _engineers_draft(cell, "ka-lab2")
    assert "must be a whole number 1..8" in e.post("/recipes/ka-lab2/render", {"feeder_images": "0"})[1]
    status, url, page = e.post("/recipes/ka-lab2/render", {"feeder_images": "1"}, timeout_s=120)
    assert "rendered rendered-1.png from the geometry, labelled with the simulator's truth" in url
    assert 'href="/recipes/ka-lab2/feeder/rendered-1.png"' in page
    points = read_points(folder / POINTS_CSV)  # the reader of `cell vision train --labels`
    (truth,) = points.values()
    assert {lab for _x, _y, lab in truth} == {0, 1}
    counts = read_labels(folder / "feeder_labels.csv", FEEDER_COLUMNS, "washers")["rendered-1.png"]
    status, _, page = e.request("GET", "/recipes/ka-lab2/feeder/rendered-1.png")
    circles = re.findall(
        r'<circle class="washer label-([a-z-]+)( unpickable)?" id="washer-(\d+)" cx="([\d.]+)" cy="([\d.]+)"',
        page,
    )
    assert status == 200 and len(circles) == counts["washers"] >= 10
    assert sum(not c[1] for c in circles) == counts["pickable"]
    assert counts["correct"] + counts["incorrect"] == counts["pickable"]
    word, _unp, _i, x, y = next(c for c in circles if not c[1] and c[0] == "correct")
    status, _, body = e.post(
        "/recipes/ka-lab2/feeder/rendered-1.png/label", {"x": x, "y": y, "label": "incorrect"}, js=True
    )
    reply = json.loads(body)
    assert status == 200 and reply["ok"] and "upside down" in reply["message"]
    after = read_labels(folder / "feeder_labels.csv", FEEDER_COLUMNS, "washers")["rendered-1.png"]
    assert (after["correct"], after["incorrect"]) == (counts["correct"] - 1, counts["incorrect"] + 1)
    e.post("/recipes/ka-lab2/feeder/rendered-1.png/label", {"x": x, "y": y, "label": "not-a-washer"}, js=True)
    after = read_labels(folder / "feeder_labels.csv", FEEDER_COLUMNS, "washers")["rendered-1.png"]
    assert after["washers"] == counts["washers"] - 1 and after["pickable"] == counts["pickable"] - 1
    assert (float(x), float(y), -2) in next(iter(read_points(folder / POINTS_CSV).values()))
    status, _, body = e.post(
        "/recipes/ka-lab2/feeder/rendered-1.png/label", {"x": "1", "y": "1", "label": "correct"}, js=True
    )
    assert status == 400 and json.loads(body)["message"] == "refused: label: no washer at x=1, y=1 px"
    status, _, body = e.post(
        "/recipes/ka-lab2/feeder/rendered-1.png/label", {"x": x, "y": y, "label": "maybe"}, js=True
    )
    assert status == 400 and "one of correct, incorrect, not-a-washer, none" in json.loads(body)["message"]
    # deleted: the image, its points and its counts
    _, url, _ = e.post("/recipes/ka-lab2/images/delete", {"image": "feeder/rendered-1.png"})
    assert "deleted feeder/rendered-1.png and its labels" in url
    assert not (folder / POINTS_CSV).exists() and not (folder / "feeder" / "rendered-1.png").exists()
    assert read_labels(folder / "feeder_labels.csv", FEEDER_COLUMNS, "washers") == {}


def test_an_upload_in_flight_holds_neither_the_runner_nor_the_other_pages(studio):
    """A client that sends an image slowly (half its body, then nothing) holds its own request only: the
    runner's loop and the HMI's other pages answer meanwhile; when the client goes, nothing is kept."""
    import socket
    import time

    cell, _recipes, _db_path = studio
    e = Client(cell.urls["hmi"])
    e.login("engineer")
    e.post("/recipes/new", {"base": "ka-20", "name": "ka-slow"})
    e.request("GET", "/recipes/ka-slow")
    folder = Path(cell.session.cfg.hmi.samples_dir) / "ka-slow" / "closeup"
    netloc = urllib.parse.urlsplit(e.base).netloc
    host, port = netloc.split(":")
    head = (
        "POST /recipes/ka-slow/upload/closeup?file=slow.png&px_per_mm=30 HTTP/1.1\r\n"
        f"Host: {netloc}\r\nCookie: {_cookie(e)}\r\nX-CSRF-Token: {e.csrf}\r\nContent-Length: {1 << 20}\r\n\r\n"
    )
    with socket.create_connection((host, int(port)), timeout=10) as s:
        s.sendall(head.encode() + b"\x89PNG" + b"\0" * (1 << 19))
        deadline = time.monotonic() + 10
        while not (folder.is_dir() and any(folder.iterdir())):  # the spool file: the body is being read
            assert time.monotonic() < deadline, "the upload was not being spooled"
            time.sleep(0.05)
        t0 = time.monotonic()
        cell.call(lambda: None)  # a round trip through the runner's loop
        status, _, _ = e.request("GET", "/recipes/ka-slow")
        assert status == 200 and time.monotonic() - t0 < 2.0
    deadline = time.monotonic() + 10
    while any(folder.iterdir()):  # the client went: the spool file is removed, no image kept
        assert time.monotonic() < deadline, f"left behind: {list(folder.iterdir())}"
        time.sleep(0.05)


@pytest.mark.slow  # a served cell of its own: a few s
def test_uploads_are_never_kept_in_the_shipped_recipes(tmp_path):
    """A cell whose Recipes area works on the shipped recipes/ (no hmi.recipes_dir, no hmi.samples_dir) keeps no
    image anywhere: an upload is refused, saying what to set, and nothing is written in the repository."""
    before = sorted(p.name for p in RECIPES_DIR.iterdir())
    with served_cell(tmp_path, Listen(hmi="127.0.0.1:0"), autostart=False) as cell:
        e = Client(cell.urls["hmi"])
        e.login("engineer")
        e.request("GET", "/recipes/ka-20")
        status, reply = _upload(e, "/recipes/ka-20/upload/closeup?file=a.png&px_per_mm=30", _closeup_png())
        _, url, _ = e.post("/recipes/ka-20/render-closeups", {"closeups": "1"})
        # without a sample folder the inspection camera's last close-up is still inspected as typed
        from cell.assemble import washer_geometry
        from sim_adapters.render import render_closeup

        scale = cell.session.cfg.calibration.inspection_px_per_mm
        geometry = washer_geometry(load_recipe("ka-20").geometry)
        part, _truth = render_closeup(geometry, px_per_mm=scale, rng=np.random.default_rng(3))
        cell.call(lambda: setattr(cell.controller, "last_inspection", (part, None, "LOT-SRV-00001")))
        status_i, _, body = e.request("GET", "/recipes/ka-20/inspection.json?image=camera")
    assert status == 409 and reply["message"] == (
        "refused: no sample folder: set hmi.samples_dir (images are not kept in recipes/)"
    )
    assert "refused: render: no sample folder: set hmi.samples_dir" in url
    inspected = json.loads(body)
    assert status_i == 200 and inspected["verdict"] == "ok" and inspected["px_per_mm"] == scale
    assert sorted(p.name for p in RECIPES_DIR.iterdir()) == before


@pytest.mark.slow  # two rendered close-ups and a measurement: a few s
def test_rendered_close_ups_are_labelled_with_their_truth_and_offered_to_measure(studio):
    from cell.qualify import CLOSEUP_COLUMNS, read_labels

    cell, recipes, _db_path = studio
    e, folder = _engineers_draft(cell, "ka-lab3")
    assert (
        "refused: closeups = '9': must be a whole number 1..8"
        in e.post("/recipes/ka-lab3/render-closeups", {"closeups": "9"})[1]
    )
    assert not (folder / "closeup").exists()  # a refusal writes nothing
    _, url, page = e.post("/recipes/ka-lab3/render-closeups", {"closeups": "2"}, timeout_s=120)
    assert (
        "rendered closeup-1.png, closeup-2.png from the geometry, labelled with the simulator's truth" in url
    )
    labels = read_labels(folder / "closeup_labels.csv", CLOSEUP_COLUMNS, "teeth")  # qualification's reader
    geometry = load_recipe(recipes / "ka-lab3.yaml").geometry
    scale = cell.session.cfg.calibration.inspection_px_per_mm
    assert labels["closeup-1.png"]["verdict"] == "ok" and labels["closeup-2.png"]["verdict"] == "defect"
    assert all(float(row["px_per_mm"]) == scale for row in labels.values())
    assert labels["closeup-1.png"]["teeth"] == geometry.tooth_count
    assert '<option value="closeup-1.png"' in page and '<option value="closeup-2.png"' in page
    # the good one measured at its scale gives back the recipe's geometry
    _, _, page = e.post("/recipes/ka-lab3/measure", {"closeup": "closeup-1.png", "px_per_mm": str(scale)})
    assert f'name="geometry.tooth_count" value="{geometry.tooth_count}"' in page
    # a next click renders new parts after them
    _, url, _ = e.post("/recipes/ka-lab3/render-closeups", {"closeups": "1"}, timeout_s=120)
    assert "rendered closeup-3.png from the geometry" in url


@pytest.mark.slow  # two rendered close-ups inspected a few times: a few s
def test_a_sample_close_up_is_inspected_with_the_recipe_as_typed(studio):
    cell, _recipes, _db_path = studio
    e, folder = _engineers_draft(cell, "ka-lab4")
    e.post("/recipes/ka-lab4/render-closeups", {"closeups": "2"}, timeout_s=120)
    _, _, page = e.request("GET", "/recipes/ka-lab4")
    assert 'data-inspection="/recipes/ka-lab4/inspection"' in page and '<option value="closeup-2.png"' in page

    def inspected(image: str, **fields) -> tuple[int, dict]:
        query = urllib.parse.urlencode({"image": image, **fields})
        status, _, body = e.request("GET", f"/recipes/ka-lab4/inspection.json?{query}")
        return status, json.loads(body)

    status, good = inspected("closeup-1.png")
    assert status == 200 and good["verdict"] == "ok" and good["label_agrees"]
    assert good["message"].startswith("good: 15 teeth") and good["message"].endswith("agrees with its label")
    status, bad = inspected("closeup-2.png")  # the first defective part of sample_render: a missing tooth
    assert (
        status == 200 and bad["verdict"] == "defect" and bad["label_agrees"] and "missing" in bad["defects"]
    )
    # typed, not saved: teeth 2.4 mm wide (+-0.3) make the good part's 1.8 mm ones defective, against its label
    status, typed = inspected("closeup-1.png", **{"geometry.tooth_width_mm": "2.4"})
    assert status == 200 and typed["verdict"] == "defect" and not typed["label_agrees"]
    assert "its label says otherwise: verdict defect (label ok)" in typed["message"]
    status, broken = inspected("closeup-1.png", **{"geometry.tooth_count": "14"})  # 14 + 3 notches != 18
    assert status == 400 and broken["message"].startswith("no inspection: form: 1 field(s) break a rule")
    assert inspected("nosuch.png")[0] == 404
    # saved, the wider teeth are the recipe's: the same question is answered anew, not from the last answer
    assert inspected("closeup-1.png")[1]["verdict"] == "ok"
    _, _, page = e.request("GET", "/recipes/ka-lab4")
    form = dict(re.findall(r'<input name="(geometry\.[^"]+)" value="([^"]*)"', page))
    assert "saved ka-lab4 v2" in e.post("/recipes/ka-lab4/save", form | {"geometry.tooth_width_mm": "2.4"})[1]
    assert inspected("closeup-1.png")[1]["verdict"] == "defect"
    # the inspection camera's last close-up (here a rendered one put where the cell keeps it): at the cell's scale
    assert inspected("camera")[0] == 404  # none taken yet
    from vision.imageio import read_gray

    part = read_gray(folder / "closeup" / "closeup-2.png")
    cell.call(lambda: setattr(cell.controller, "last_inspection", (part, None, "LOT-SRV-00007")))
    status, last = inspected("camera")
    assert status == 200 and last["verdict"] == "defect" and last["message"].endswith("no label row")
    assert last["px_per_mm"] == cell.session.cfg.calibration.inspection_px_per_mm
    _, _, page = e.request("GET", "/recipes/ka-lab4")
    assert '<option value="camera">the inspection camera&#39;s last</option>' in page
    cell.call(lambda: setattr(cell.controller, "last_inspection", None))
    # the drawing: a PNG of the close-up's size
    with e.opener.open(f"{e.base}/recipes/ka-lab4/inspection.png?image=closeup-1.png", timeout=30) as r:
        png = r.read()
    assert r.headers["Content-Type"] == "image/png" and png[:8] == b"\x89PNG\r\n\x1a\n"
    assert struct.unpack(">II", png[16:24]) == (1360, 1024)  # width, height of the rig's frame
