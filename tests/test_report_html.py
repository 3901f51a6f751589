"""HTML reports (``eval odom|depth --html``, the demo's report.html) opened in headless Chromium:
everything loads with no network, no console error, and every number shown is the JSON's.

The browser tests skip, saying why, where Chromium is absent (Debian: ``apt-get install chromium``;
.ci/run installs it). The checks that need no browser run everywhere.
"""

from __future__ import annotations

import json
import re
from html.parser import HTMLParser
from pathlib import Path

import numpy as np
import pytest
from _chromium import SKIP_REASON, check_cells, check_loaded, find_chromium, inspect_page
from test_turns import PLAN, drive

from undeepvo.cli import main
from undeepvo.data.kitti import write_depth_png, write_image, write_poses
from undeepvo.evaluation.html import lookup, page, video_section, write_page

needs_chromium = pytest.mark.skipif(find_chromium() is None, reason=SKIP_REASON)


@pytest.fixture(scope="module")
def odometry_page(tmp_path_factory) -> Path:
    """``eval odom --json --html`` of a drive with three turns against an estimate with a scale
    error, noise, and its last turn taken the wrong way."""
    folder = tmp_path_factory.mktemp("odom")
    gt = drive(PLAN)
    wrong_last_turn = [*PLAN[:-2], (PLAN[-2][0], -PLAN[-2][1]), PLAN[-1]]
    est = drive(wrong_last_turn, step_m=1.1, noise_deg=0.05, seed=3)
    write_poses(folder / "gt" / "07.txt", gt)
    write_poses(folder / "est" / "07.txt", est)
    args = ["eval", "odom", "--gt", str(folder / "gt"), "--est", str(folder / "est"),
            "--json", str(folder / "out" / "odom.json"), "--html", str(folder / "out" / "odom.html")]
    assert main(args) == 0
    return folder / "out" / "odom.html"


@pytest.fixture(scope="module")
def depth_page(tmp_path_factory) -> Path:
    """``eval depth --html`` of a KITTI-layout folder: depth_2 beside image_2, predictions as .npy."""
    folder = tmp_path_factory.mktemp("depth")
    seq = folder / "sequences" / "04"
    rng = np.random.default_rng(0)
    for sub in ("image_2", "depth_2"):
        (seq / sub).mkdir(parents=True)
    (folder / "pred").mkdir()
    for k in range(5):
        write_image(seq / "image_2" / f"{k:06d}.png", rng.integers(0, 255, (40, 96, 3), dtype=np.uint8))
        gt = np.linspace(4.0, 40.0, 96)[None].repeat(40, 0)
        gt[:, ::7] = 0.0  # no value
        write_depth_png(seq / "depth_2" / f"{k:06d}.png", gt)
        np.save(folder / "pred" / f"{k:06d}.npy", (gt + 2.0).astype(np.float32))
    html = folder / "depth.html"
    assert main(["eval", "depth", "--gt", str(seq / "depth_2"), "--pred", str(folder / "pred"),
                 "--json", str(folder / "depth.json"), "--html", str(html)]) == 0
    return html


class _Collector(HTMLParser):
    def __init__(self):
        super().__init__()
        self.tags: list[tuple[str, dict]] = []

    def handle_starttag(self, tag, attrs):
        self.tags.append((tag, dict(attrs)))


def parse(html_path: Path) -> list[tuple[str, dict]]:
    collector = _Collector()
    collector.feed(html_path.read_text())
    return collector.tags


# ---------------------------------------------------------------------------------------------
# Without a browser
# ---------------------------------------------------------------------------------------------


def test_pages_are_self_contained_and_forbid_the_network(odometry_page, depth_page):
    for html_path in (odometry_page, depth_page):
        tags = parse(html_path)
        links = [a.get("src") or a.get("href") for _, a in tags if a.get("src") or a.get("href")]
        assert links and all(link.startswith("data:") for link in links), links  # everything embedded
        csp = next(a["content"] for t, a in tags if t == "meta" and a.get("http-equiv") == "Content-Security-Policy")
        assert "default-src 'none'" in csp and "http" not in csp
        assert not re.search(r"https?://(?!www\.w3\.org/2000/svg)", html_path.read_text())  # only the SVG namespace


def test_every_table_number_names_its_json_value(odometry_page, depth_page):
    for html_path in (odometry_page, depth_page):
        cells = [{"source": a["data-source"], "path": a["data-path"], "value": a["data-value"], "text": None,
                  "table": ""} for t, a in parse(html_path) if t == "td" and "data-source" in a]
        document = json.loads(html_path.with_suffix(".json").read_text())
        for c in cells:
            from undeepvo.evaluation.html import lookup

            assert c["source"] == html_path.with_suffix(".json").name  # the --json file, beside the page
            expected = lookup(document, c["path"])
            assert (c["value"] == "null") if expected is None else float(c["value"]) == float(expected)
        assert len(cells) >= 8  # the depth page: images + 7 metrics; the odometry page has far more


def test_without_json_the_cells_point_at_the_page_s_own_copy(odometry_page, tmp_path):
    folder = odometry_page.parent.parent
    html = tmp_path / "alone.html"
    assert main(["eval", "odom", "--gt", str(folder / "gt"), "--est", str(folder / "est"), "--html", str(html)]) == 0
    text = html.read_text()
    opening = '<script type="application/json" id="result-json">'
    start = text.index(opening) + len(opening)
    embedded = json.loads(text[start: text.index("</script>", start)])
    cells = [a for t, a in parse(html) if t == "td" and "data-source" in a]
    assert cells and all(a["data-source"] == "embedded" for a in cells)
    for a in cells:
        expected = lookup(embedded, a["data-path"])
        assert (a["data-value"] == "null") if expected is None else float(a["data-value"]) == float(expected)


def test_the_turn_table_shows_the_wrong_way_turn(odometry_page):
    text = odometry_page.read_text()
    table = text[text.index('id="turns-07"'):]
    table = table[: table.index("</table>")]
    assert table.count("<tr>") == 4 and table.count("wrong way") == 1  # header + 3 turns, the last one wrong
    assert "2 of 3 turns in the right direction" in text


# ---------------------------------------------------------------------------------------------
# In headless Chromium
# ---------------------------------------------------------------------------------------------


@needs_chromium
def test_odometry_page_in_chromium(odometry_page, tmp_path):
    # Move the frame slider as a user would; the readout must follow it.
    move = """(() => { const s = document.querySelector('figure.traj input[type=range]');
      s.value = '60'; s.dispatchEvent(new Event('input'));
      return [document.querySelector('figure.traj output').textContent,
              document.querySelector('circle[data-line="gt"]').getAttribute('cx')]; })()"""
    report = inspect_page(odometry_page, tmp_path, script=move)
    check_loaded(report, images=2, videos=0)  # the devkit-style top view and the error-by-length plot
    assert {"odometry", "per-length", "turns-07"} <= set(report["tables"])
    embedded = json.loads(odometry_page.with_suffix(".json").read_text())
    assert check_cells(report["cells"], odometry_page.parent, embedded) > 20
    readout, cx = report["script"]
    gt = drive(PLAN)
    assert readout.startswith(f"frame 60: ground truth ({gt[60, 0, 3]:.1f}, {gt[60, 2, 3]:.1f}) m")
    assert float(cx) > 0


@needs_chromium
def test_depth_page_in_chromium(depth_page, tmp_path):
    report = inspect_page(depth_page, tmp_path)
    check_loaded(report, images=3, videos=0)  # three strips: image | prediction | GT
    # images + 7 metrics, then 4 distance bands x (Abs Rel, median ratio), each checked against the JSON
    assert check_cells(report["cells"], depth_page.parent) == 8 + 8


@needs_chromium
def test_video_plays_embedded_and_beside_the_page(tmp_path):
    pytest.importorskip("imageio_ffmpeg", reason='needs the [video] extra: pip install "undeepvo[video]"')
    from undeepvo.inference.video import VideoWriter

    clip = tmp_path / "media" / "clip.mp4"
    with VideoWriter(clip, 10, (64, 32)) as writer:
        for k in range(12):
            writer.write(np.full((32, 64, 3), 20 * k, np.uint8))
    parts = [video_section(clip, tmp_path, caption="embedded"), video_section(clip, tmp_path, embed_max_bytes=0)]
    html = write_page(tmp_path / "video.html", page("videos", parts))
    assert 'src="media/clip.mp4"' in html.read_text()  # the second one is linked, relative to the page
    report = inspect_page(html, tmp_path / "browser")
    check_loaded(report, images=0, videos=2)
    assert all(v["videoWidth"] == 64 and v["duration"] == pytest.approx(1.2) for v in report["videos"])


@needs_chromium
def test_the_checks_catch_a_broken_page(tmp_path):
    # The checks can fail: a missing image, a video that is not one, and a script error.
    (tmp_path / "bad.mp4").write_bytes(b"not a video")
    broken = page("broken", ['<img src="missing.png">', video_section(tmp_path / "bad.mp4", tmp_path),
                             "<script>undefinedFunction()</script>"])
    report = inspect_page(write_page(tmp_path / "broken.html", broken), tmp_path / "browser")
    assert report["images"][0]["naturalWidth"] == 0
    assert report["videos"][0]["readyState"] < 2
    assert any("undefinedFunction" in e for e in report["console_errors"])
    with pytest.raises(AssertionError):
        check_loaded(report, images=1, videos=1)
