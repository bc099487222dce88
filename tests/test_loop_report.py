"""report.html: self-contained, loads in a real headless browser without console errors, every
figure present and decoded; the paper comparison table refuses missing figures."""

import base64
import io
import re

import matplotlib.pyplot as plt
import numpy as np
import pytest

from cvrepair_rs import InputError
from cvrepair_rs import report as rep


def _sample_report() -> rep.Report:
    r = rep.Report("cvrepair test report", "synthetic")
    r.heading("Figures")
    for k in range(3):
        fig, ax = plt.subplots()
        ax.plot(np.arange(10), np.arange(10) ** (k + 1))
        r.figure(f"f{k}", f"Figure {k}", fig, "a curve")
    iters = [{"iteration": i, "true_max_excess_mm": 3.0 / (i + 1) ** 3, "measured_max_excess_mm": 3.1 / (i + 1) ** 3,
              "true_max_gouge_mm": 0.0} for i in range(4)]
    r.figure("loop", "Loop residual", rep.loop_residual_figure(iters, 0.1))
    run = {k: {"value": v, "std": s, "truth": v} for k, (v, s) in rep.PAPER.items()}
    r.table("Paper vs this run", ["quantity", "paper", "this run", "truth"], rep.paper_comparison_rows(run))
    r.text("<script>alert('not code')</script> is escaped")
    return r


def test_report_is_self_contained_and_figures_decode(tmp_path) -> None:
    r = _sample_report()
    path = tmp_path / "report.html"
    r.write(path)
    text = path.read_text()
    # No external resource of any kind.
    assert not re.search(r'(src|href)="(?!data:)', text)
    assert "http://" not in text and "https://" not in text
    imgs = re.findall(r'src="data:image/png;base64,([^"]+)"', text)
    assert len(imgs) == len(r.figure_keys) == 4
    for b64 in imgs:
        img = plt.imread(io.BytesIO(base64.b64decode(b64)), format="png")
        assert img.shape[0] > 100 and img.shape[1] > 100
        assert float(img[..., :3].std()) > 0.01  # not a blank image
    assert "&lt;script&gt;alert" in text


def test_paper_table_refuses_a_missing_figure() -> None:
    run = {k: {"value": 1.0} for k in rep.PAPER if k != "d_rc_mm"}
    with pytest.raises(InputError, match="d_rc_mm"):
        rep.paper_comparison_rows(run)
    with pytest.raises(InputError, match="used twice"):
        r = rep.Report("x")
        r.figure("a", "A", plt.figure())
        r.figure("a", "A", plt.figure())


@pytest.fixture(scope="module")
def chromium() -> str:
    exe = rep.find_chromium()
    if exe is None:
        pytest.skip("chromium is not installed (Debian: apt-get install -y chromium); browser check skipped")
    return exe


def test_report_loads_in_headless_chromium_without_errors(tmp_path, chromium) -> None:
    path = tmp_path / "report.html"
    _sample_report().write(path)
    seen = rep.browser_check(path, screenshot_path=tmp_path / "report.png")
    assert seen["console"] == [], seen["console"]
    assert seen["figures"] == 4 and seen["figures_loaded"] == 4
    for key in ("f0", "f1", "f2", "loop"):
        assert f'id="fig-{key}"' in seen["dom"]
    shot = plt.imread(seen["screenshot"])
    assert shot.shape[0] > 500 and float(shot[..., :3].std()) > 0.01


def test_browser_check_sees_broken_pages(tmp_path, chromium) -> None:
    # The check must be able to fail: a JS error and a corrupt image are both reported.
    path = tmp_path / "broken.html"
    good = _sample_report().render()
    broken = good.replace("</main>", "</main><script>definitelyNotDefined();</script>", 1)
    broken = re.sub(r'base64,[^"]{200}', "base64,AAAA", broken, count=1)
    path.write_text(broken)
    seen = rep.browser_check(path)
    assert any("definitelyNotDefined" in ln for ln in seen["console"]), seen["console"]
    assert seen["figures_loaded"] == 3
