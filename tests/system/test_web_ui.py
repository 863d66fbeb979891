"""The Dagster web UI on the project's workspace, driven in Debian's headless Chromium through
Playwright: the asset graph shows the pipeline's assets and an asset page shows a
materialisation's metadata. The server listens on loopback only."""

from __future__ import annotations

import base64
import json
import os
import pickle
import shutil
import signal
import socket
import subprocess
import time
import urllib.request
from collections.abc import Iterator
from pathlib import Path

import dagster as dg
import pytest
from playwright.sync_api import Page, sync_playwright

from emdb_assets.assets.ingest import raw_capture_inventory
from emdb_assets.io_managers import pipeline_resources
from emdb_assets.resources import CaptureRoots

REPO = Path(__file__).resolve().parents[2]
CHROMIUM = "/usr/bin/chromium"
# Debian's Chromium in a closed network: no sandbox as root, no background connections.
CHROMIUM_ARGS = ["--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run", "--disable-background-networking",
                 "--disable-component-update", "--disable-sync"]


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.fixture(scope="module")
def webserver(sim, tmp_path_factory) -> Iterator[str]:
    """``dagster-webserver`` on a fresh instance where ``raw_capture_inventory`` was materialised."""
    root = tmp_path_factory.mktemp("web_ui")
    home, out = root / "home", root / "out"
    home.mkdir()
    shutil.copy(REPO / "dagster_home" / "dagster.yaml", home / "dagster.yaml")
    with dg.DagsterInstance.from_config(str(home)) as instance:
        resources = pipeline_resources(CaptureRoots(raw_root=str(sim.out), output_root=str(out)))
        assert dg.materialize([raw_capture_inventory], instance=instance, resources=resources).success
    port = _free_port()
    env = {**os.environ, "DAGSTER_HOME": str(home), "EMDB_RAW_ROOT": str(sim.out), "EMDB_OUTPUT_ROOT": str(out)}
    log = open(root / "webserver.log", "wb")
    server = subprocess.Popen([str(REPO / ".venv" / "bin" / "dagster-webserver"), "-h", "127.0.0.1", "-p", str(port),
                               "-w", "workspace.yaml"], cwd=REPO, env=env, stdout=log, stderr=subprocess.STDOUT,
                              start_new_session=True)
    url = f"http://127.0.0.1:{port}"
    try:
        deadline = time.monotonic() + 120
        while True:
            try:
                with urllib.request.urlopen(f"{url}/server_info", timeout=5) as r:
                    assert json.load(r)["dagster_webserver_version"]
                break
            except OSError as exc:
                if server.poll() is not None or time.monotonic() > deadline:
                    log = (root / "webserver.log").read_text()[-2000:]
                    raise RuntimeError(f"webserver did not start: {log}") from exc
                time.sleep(1)
        yield url
    finally:
        os.killpg(server.pid, signal.SIGTERM)
        try:
            server.wait(timeout=30)
        except subprocess.TimeoutExpired:
            os.killpg(server.pid, signal.SIGKILL)
        log.close()


@pytest.fixture(scope="module")
def page(webserver) -> Iterator[Page]:
    with sync_playwright() as p:
        browser = p.chromium.launch(executable_path=CHROMIUM, args=CHROMIUM_ARGS, headless=True)
        yield browser.new_page(viewport={"width": 4000, "height": 4000})  # the whole fitting group, checks included
        browser.close()


def _shows(page: Page, *texts: str) -> None:
    for text in texts:  # a visible element with exactly this text (a truncated breadcrumb does not count)
        page.get_by_text(text, exact=True).filter(visible=True).first.wait_for(timeout=60_000)


def test_asset_graph_shows_the_pipeline(webserver, page):
    page.goto(f"{webserver}/asset-groups")
    _shows(page, "Global asset lineage", *("raw", "ingest", "calibration", "sync", "fitting", "evaluation", "release"))
    page.goto(f"{webserver}/locations/emdb_pipeline/asset-groups/fitting")  # the group and its upstream nodes
    _shows(page, "stage1_fit", "stage2_fit", "stage2_fit_no_rec", "stage2_fit_no_prior", "temporal_fit", "emp_fit",
           "synced_streams", "subject_shape", "skin_to_sensor_offsets")
    page.goto(f"{webserver}/assets/emp_fit?view=lineage")  # one asset's neighbours across groups
    _shows(page, "emp_fit", "temporal_fit", "sequence_evaluation", "emdb1_split", "emdb2_split", "release_sequence")


def test_asset_page_shows_materialisation_metadata(webserver, page):
    page.goto(f"{webserver}/assets/raw_capture_inventory")
    # the metadata table: keys, the frame count of the two 5 s sequences, the inventory's rows
    _shows(page, "Latest materialization", "sequences", "frames", "300", "00_arm_rotations", "01_jog_circle")


def listening_addresses(port: int) -> set[str]:
    """Local addresses (IPv4 dotted or IPv6 hex) of the sockets listening on ``port``."""
    found = set()
    for table in ("/proc/net/tcp", "/proc/net/tcp6"):
        for line in Path(table).read_text().splitlines()[1:]:
            local, state = line.split()[1], line.split()[3]
            address, hex_port = local.split(":")
            if state == "0A" and int(hex_port, 16) == port:
                found.add(socket.inet_ntoa(bytes.fromhex(address)[::-1]) if len(address) == 8 else address)
    return found


def test_webserver_listens_on_loopback_only(webserver):
    assert listening_addresses(int(webserver.rsplit(":", 1)[1])) == {"127.0.0.1"}


def test_chromium_plays_the_release_video(pipeline, page):
    """The release video is H.264 that a browser's video element plays through: its duration and
    decoded frame count read back in Chromium equal the sequence's."""
    roots, _, _ = pipeline
    folder = roots.release / "P0" / "01_jog_circle"
    with open(folder / "P0_01_jog_circle_data.pkl", "rb") as fh:
        n = pickle.load(fh)["n_frames"]
    page.set_content("<video id=v muted></video>")
    assert page.evaluate("v.canPlayType('video/mp4; codecs=\"avc1.640016\"')") == "probably"
    played = page.evaluate("""async (data) => {
        v.src = 'data:video/mp4;base64,' + data;
        await new Promise((ok, bad) => { v.onloadedmetadata = ok; v.onerror = () => bad(v.error.message); });
        await new Promise(ok => { v.onended = ok; v.playbackRate = 4; v.play(); });
        return {duration: v.duration, frames: v.getVideoPlaybackQuality().totalVideoFrames, width: v.videoWidth}; }""",
                           base64.b64encode((folder / "P0_01_jog_circle_video.mp4").read_bytes()).decode())
    assert played["frames"] == n and abs(played["duration"] - n / 30.0) < 1e-6
    assert played["width"] == 2 * 160  # the RGB beside the overlay, at the capture's width
