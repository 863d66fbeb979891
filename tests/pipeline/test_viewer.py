"""The browser viewer of a released sequence, in Debian's headless Chromium through Playwright: the
page that ``release_sequence`` wrote loads from ``file://`` with no other request and no console
error, holds the pickle's frames, skins the mesh where the body model puts it, draws the phone's
frustum at the release's camera pose of the frame it is scrubbed to, and shows a body; a bad
pickle is one line from ``emdb-view``."""

from __future__ import annotations

import os
import shutil
import subprocess
from collections.abc import Iterator
from pathlib import Path

import cv2
import numpy as np
import pytest
from helpers import KEYS
from playwright.sync_api import Page, sync_playwright

from emdb_core.body.model import BodyModel, numpy_forward
from emdb_core.io.emdb_pickle import read_emdb_pickle, write_emdb_pickle
from emdb_core.io.release_reader import load_sequence
from emdb_core.release.viewer import BACKGROUND, FRUSTUM_DEPTH_M, skinning_error_mm, viewer_path, write_viewer

REPO = Path(__file__).resolve().parents[2]
CHROMIUM = "/usr/bin/chromium"
# Debian's Chromium in a closed network (no sandbox as root, no background connections), drawing
# WebGL in software: headless Chromium has no GPU here
CHROMIUM_ARGS = ["--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run", "--disable-background-networking",
                 "--disable-component-update", "--disable-sync", "--enable-unsafe-swiftshader"]


@pytest.fixture(scope="module")
def release(pipeline) -> Path:
    roots, _, _ = pipeline
    return roots.release / "P0" / KEYS[0].split("_", 1)[1]  # the studio sequence: it has ground truth


@pytest.fixture(scope="module")
def opened(release) -> Iterator[tuple[Page, list[str], list[str]]]:
    """The studio sequence's page, loaded; the page, its requests and its console errors."""
    with sync_playwright() as p:
        browser = p.chromium.launch(executable_path=CHROMIUM, args=CHROMIUM_ARGS, headless=True)
        page = browser.new_page(viewport={"width": 1280, "height": 800})
        requests, errors = [], []
        page.on("request", lambda r: requests.append(r.url))
        page.on("console", lambda m: errors.append(m.text) if m.type == "error" else None)
        page.on("pageerror", lambda e: errors.append(str(e)))
        page.goto(viewer_path(release).as_uri())
        page.wait_for_function("window.viewerState && window.viewerState.ready", timeout=60_000)
        yield page, requests, errors
        browser.close()


def test_the_page_loads_from_the_file_alone(release, opened):
    page, requests, errors = opened
    assert requests == [viewer_path(release).as_uri()] and errors == []
    assert page.evaluate("viewerState.nFrames") == load_sequence(release)["n_frames"]


def test_scrubbing_shows_the_releases_camera_and_the_models_mesh(release, opened):
    page, _, _ = opened
    data = load_sequence(release)
    cam, s = data["camera"], data["smpl"]
    K, T = cam["intrinsics"], cam["extrinsics"]
    k = data["n_frames"] * 2 // 3
    page.evaluate(f"viewerShow({k})")
    R, t = T[k, :3, :3], T[k, :3, 3]
    corners = [((u - K[0, 2]) / K[0, 0], (v - K[1, 2]) / K[1, 1], 1.0)
               for u, v in ((0, 0), (cam["width"], 0), (cam["width"], cam["height"]), (0, cam["height"]))]
    expected = [R.T @ (FRUSTUM_DEPTH_M * np.array(c) - t) for c in [(0.0, 0.0, 0.0), *corners]]
    assert page.evaluate("viewerState.frame") == k
    np.testing.assert_allclose(page.evaluate("viewerState.frustum"), expected, atol=1e-4)
    model = BodyModel(data["gender"])
    truth = numpy_forward(model, s["poses_root"][k:k + 1], s["poses_body"][k:k + 1], s["trans"][k:k + 1], s["betas"])
    vertices = np.arange(0, model.num_vertices, 97)
    skinned = np.array(page.evaluate(f"{list(map(int, vertices))}.map((i) => viewerState.vertex(0, i))"))
    error = 1000 * np.linalg.norm(skinned - truth["vertices"][0, vertices], axis=1)
    bound = skinning_error_mm(model, s, np.array([k]))[1] + 0.1  # what the page leaves out, + float32
    assert error.max() < bound, (error.max(), bound)


def test_frame_0_shows_a_body_and_its_truth_toggles(release, opened, tmp_path):
    page, _, _ = opened
    page.evaluate("viewerShow(0)")
    page.wait_for_timeout(200)
    view = page.locator("#view canvas")
    shown = view.screenshot(path=str(tmp_path / "viewer.png"))
    if os.environ.get("EMDB_GALLERY_OUT"):  # the README's gallery picture
        shutil.copy(tmp_path / "viewer.png", Path(os.environ["EMDB_GALLERY_OUT"]) / "viewer.png")
    page.keyboard.press("g")
    page.keyboard.press("f")  # without the truth and the floor: the fit alone over the background
    page.wait_for_timeout(200)
    assert page.evaluate("viewerState.visible") == {"ground truth": False, "root trajectory": True,
                                                    "camera path": True, "floor": False, "RGB panel": True}
    with_all = cv2.imdecode(np.frombuffer(shown, np.uint8), cv2.IMREAD_COLOR).astype(int)
    fit_only = cv2.imdecode(np.frombuffer(view.screenshot(), np.uint8), cv2.IMREAD_COLOR).astype(int)
    background = np.array([int(BACKGROUND[i:i + 2], 16) for i in (5, 3, 1)])  # BGR
    body = (np.abs(fit_only - background).max(axis=-1) > 30).mean()
    assert 0.01 < body < 0.5, body  # a body, not an empty or a broken canvas
    assert (np.abs(with_all - fit_only).max(axis=-1) > 30).mean() > 0.005  # the truth and the floor were drawn
    page.keyboard.press("g")
    page.keyboard.press("f")


@pytest.mark.parametrize(("damage", "message"), [("truncate", "cannot load pickle"), ("remove", "file not found"),
                                                 ("extreme", "smpl.trans reaches 1e+308, beyond 1e+04"),
                                                 ("out_folder", "is a folder; name the HTML file to write")])
def test_a_bad_pickle_is_one_line(release, tmp_path, damage, message):
    folder = tmp_path / "P0" / release.name
    shutil.copytree(release, folder)
    pickle = folder / f"P0_{release.name}_data.pkl"
    args = []
    if damage == "truncate":
        pickle.write_bytes(pickle.read_bytes()[:100])
    elif damage == "remove":
        pickle.unlink()
    elif damage == "extreme":  # finite in float64, inf in the page's float32
        record = read_emdb_pickle(pickle)
        record["smpl"]["trans"] = np.full(record["smpl"]["trans"].shape, 1e308)
        write_emdb_pickle(pickle, record)
    else:
        args, pickle = ["--out", str(tmp_path)], tmp_path
    done = subprocess.run([REPO / ".venv" / "bin" / "emdb-view", folder, *args], capture_output=True, text=True)
    lines = done.stderr.strip().splitlines()
    assert done.returncode == 2 and len(lines) == 1 and lines[0].startswith("emdb-view: error: "), done.stderr
    assert str(pickle) in lines[0] and message in lines[0]


def test_a_hostile_name_stays_text_and_only_the_hashed_script_runs(release, opened, tmp_path):
    """A sequence name holding an HTML comment opener and script tags (which, inlined as they are,
    swallowed the page's script: it loaded blank) reaches the page as text; the page's policy
    admits its own script by hash, nothing inline besides."""
    folder = tmp_path / "P0" / release.name
    shutil.copytree(release, folder)
    path = folder / f"P0_{release.name}_data.pkl"
    record = read_emdb_pickle(path)
    hostile = "<!--<script>window.pwned=1</script><img src=x onerror=window.pwned=2>&amp;"
    record["name"] = hostile
    write_emdb_pickle(path, record)
    page_path = write_viewer(folder, BodyModel)
    text = page_path.read_text()
    assert text.count("<script") == 2 and "'unsafe-inline'" not in text.split("script-src")[1].split('"')[0]
    page = opened[0].context.browser.new_page()  # the module's browser: one Playwright at a time
    errors = []
    page.on("pageerror", lambda e: errors.append(str(e)))
    page.goto(page_path.as_uri())
    page.wait_for_function("window.viewerState && window.viewerState.ready", timeout=60_000)
    assert page.title() == hostile and page.evaluate("window.pwned") is None and errors == []
    injected = page.evaluate("""() => { const s = document.createElement('script');
        s.textContent = 'window.pwned = 3'; document.body.appendChild(s); return window.pwned; }""")
    assert injected is None  # an inline script without the hash is blocked
    page.close()
