"""The dashboard in headless Chromium against a live server on free ports: log in, arm, throw,
see the bounce counter rise, change a parameter, get a 422 for a bad one, download a recording;
at 1280×800 and 1920×1080 every panel in each state (disarmed, juggling, fault, a parameter
error, calibration, recordings) is photographed and nothing overflows its panel; the API docs
render with no request leaving the machine.

Needs Debian's ``/usr/bin/chromium`` (``.ci/run`` installs it). Without it these tests skip
loudly — unless ``REQUIRE_BROWSER=1`` (CI), where a missing browser is a failure. The
screenshots go to ``$JUGGLER_SCREENSHOTS`` if set (to look at them), else a temporary folder.
"""

import os
import re
import shutil
import threading
import time
import warnings
from pathlib import Path

import httpx
import pytest
import uvicorn

from app.auth import ApiToken
from app.runtime import Runtime
from app.server import create_app
from core.settings import Settings

from .conftest import free_port, make_ready, port_is_free

pytestmark = pytest.mark.browser

TOKEN = ApiToken("browser-test-token-0123456789", "settings")
AUTH = {"Authorization": f"Bearer {TOKEN.value}"}
CHROMIUM_ARGS = [
    "--no-sandbox",
    "--disable-gpu",
    "--disable-background-networking",
    "--disable-component-update",
    "--disable-sync",
    "--no-first-run",
]
MCAP_MAGIC = b"\x89MCAP0\r\n"


def _chromium() -> str | None:
    for candidate in (
        "/usr/bin/chromium",
        shutil.which("chromium"),
        shutil.which("chromium-browser"),
    ):
        if candidate and Path(candidate).exists():
            return candidate
    return None


@pytest.fixture(scope="module")
def browser():
    exe = _chromium()
    if exe is None:
        message = "NO CHROMIUM FOUND (/usr/bin/chromium): browser tests of the dashboard NOT RUN"
        if os.environ.get("REQUIRE_BROWSER") == "1":
            pytest.fail(message + " and REQUIRE_BROWSER=1")
        warnings.warn(message, stacklevel=1)
        pytest.skip(message)
    from playwright.sync_api import sync_playwright

    with sync_playwright() as p:
        b = p.chromium.launch(executable_path=exe, headless=True, args=CHROMIUM_ARGS)
        yield b
        b.close()


@pytest.fixture(scope="module")
def server(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("browser")
    port, vport = free_port(), free_port()
    s = Settings()
    s = s.model_copy(
        update={
            "server": s.server.model_copy(
                update={"port": port, "viser_port": vport, "calibration_dir": tmp / "calibration"}
            ),
            "robot": s.robot.model_copy(
                update={"rsi": s.robot.rsi.model_copy(update={"listen_port": 0})}
            ),
            "recordings": s.recordings.model_copy(update={"dir": tmp / "recordings"}),
            "sim": s.sim.model_copy(update={"auto_throw": False}),
            # a watchdog that tolerates the scheduling hiccups of a shared 2-core machine
            "safety": s.safety.model_copy(update={"watchdog_s": 2.0}),
        }
    )
    runtime = Runtime(s)
    app = create_app(runtime, token=TOKEN)
    srv = uvicorn.Server(uvicorn.Config(app, host="127.0.0.1", port=port, log_level="warning"))
    th = threading.Thread(target=srv.run, name="test-uvicorn")
    th.start()
    deadline = time.monotonic() + 30
    while not srv.started and time.monotonic() < deadline:
        time.sleep(0.05)
    assert srv.started
    yield f"http://127.0.0.1:{port}", runtime, vport
    srv.should_exit = True
    th.join(timeout=30)
    assert not th.is_alive()
    assert port_is_free(port)


def _open_page(browser, server, with_3d_view: bool):
    base, _, vport = server
    # Playwright's string predicates need eval, which the page's CSP forbids; the screenshot
    # test (with the 3D view) runs under the real policy and fails on any violation.
    context = browser.new_context(
        viewport={"width": 1500, "height": 1100},
        accept_downloads=True,
        bypass_csp=not with_3d_view,
    )
    if not with_3d_view:
        # software WebGL costs whole seconds of CPU per page; only the screenshot needs it
        context.route(f"http://127.0.0.1:{vport}/**", lambda route: route.abort())
    pg = context.new_page()
    errors: list[str] = []
    pg.on("pageerror", lambda e: errors.append(str(e)))
    pg.on(
        "console",
        lambda m: errors.append(m.text) if "Content Security Policy" in m.text else None,
    )
    pg.goto(f"{base}/")
    return context, pg, errors


@pytest.fixture
def page(browser, server):
    context, pg, errors = _open_page(browser, server, with_3d_view=False)
    yield pg
    context.close()
    assert not errors, errors


@pytest.fixture
def page_3d(browser, server):
    context, pg, errors = _open_page(browser, server, with_3d_view=True)
    yield pg
    context.close()
    assert not errors, errors


def _ready(runtime) -> None:
    """Arming needs the link up, frames paired and the racket home (see ``make_ready``)."""
    make_ready(runtime)


def _login(pg) -> None:
    pg.wait_for_selector("#login:not([hidden])")
    pg.fill("#login-token", TOKEN.value)
    pg.click("#login-submit")
    pg.wait_for_selector("#login", state="hidden")


def test_login_prompt_refuses_a_wrong_token_and_keeps_it_out_of_the_page(page, server):
    base, _, _ = server
    html = httpx.get(f"{base}/").text + httpx.get(f"{base}/static/app.js").text
    assert TOKEN.value not in html
    assert page.is_disabled("#btn-arm") and page.is_enabled("#btn-estop")
    page.fill("#login-token", "wrong-token-0123456789")
    page.click("#login-submit")
    page.wait_for_selector("#login-error:text('wrong token')")
    page.fill("#login-token", TOKEN.value)
    page.click("#login-submit")
    page.wait_for_selector("#login", state="hidden")
    assert page.text_content("#who") == "operator"
    assert page.evaluate("sessionStorage.getItem('juggler.token')") == TOKEN.value
    assert page.is_enabled("#btn-arm")


def test_arm_throw_and_the_bounce_counter_rises(page, server):
    _, runtime, _ = server
    _ready(runtime)
    _login(page)
    page.click("#btn-arm")
    page.wait_for_function(
        "['armed', 'waiting'].includes(document.getElementById('mode').textContent)", timeout=5000
    )
    page.click("#btn-throw")
    # live telemetry over the authenticated WebSocket (not the view-only polling)
    page.wait_for_function("ws !== null && ws.readyState === WebSocket.OPEN && pollTimer === null")
    page.wait_for_function("plots.height.series.get('true height').points.length > 5", timeout=5000)
    page.wait_for_function(
        "Number(document.getElementById('bounces').textContent) >= 1", timeout=15000
    )
    page.click("#btn-estop")
    page.wait_for_function("document.getElementById('mode').textContent === 'e-stopped'")
    assert runtime.state().mode.value == "e-stopped"
    page.click("#btn-reset")
    page.wait_for_function("document.getElementById('mode').textContent === 'disarmed'")


def test_a_camera_stall_shows_fault_with_its_reason_until_reset(page, server):
    """Issue 15: a disarm nobody asked for is FAULT on the badge with its reason, in the
    message line, until reset clears both; the robot link's badge stays green meanwhile."""
    base, runtime, _ = server
    _ready(runtime)
    _login(page)
    # the link's badge: its level from what the link reports (red down, amber late, ...)
    page.wait_for_function("document.getElementById('rsi-badge').dataset.level !== undefined")
    up = "{connected: true, cycle_ms: 12, reply_us_p99: 900, status: 'up'}"
    assert page.evaluate(f"rsiLevel({up}, 0)") == ["ok", "up"]
    assert page.evaluate(f"rsiLevel({{...{up}, connected: false}}, 0)")[0] == "bad"
    assert page.evaluate(f"rsiLevel({up}, 3)")[0] == "bad"
    assert page.evaluate(f"rsiLevel({up}, 0.5)")[0] == "warn"
    assert page.evaluate(f"rsiLevel({{...{up}, reply_us_p99: 7000}}, 0)")[0] == "warn"
    assert page.evaluate(f"rsiLevel({{...{up}, reply_us_p99: 11000}}, 0)")[0] == "bad"
    mismatch = page.evaluate(f"rsiLevel({{...{up}, status: 'up; cycle 4 ms, set 12'}}, 0)")
    assert mismatch == ["warn", "up; cycle 4 ms, set 12"]
    page.click("#btn-arm")
    page.wait_for_function(
        "['armed', 'waiting'].includes(document.getElementById('mode').textContent)", timeout=5000
    )
    r = httpx.post(f"{base}/api/sim/fault", json={"spec": "stall:3"}, headers=AUTH, timeout=10.0)
    assert r.status_code == 200, r.text
    page.wait_for_function("document.getElementById('mode').textContent === 'fault'", timeout=10000)
    reason = page.text_content("#mode-reason")
    assert "camera silent" in reason, reason
    message = page.text_content("#message")
    assert message.startswith("FAULT") and reason in message and "RESET" in message
    assert page.get_attribute("#mode", "data-mode") == "fault"
    assert runtime.state().mode.value == "fault"
    page.click("#btn-reset")
    page.wait_for_function("document.getElementById('mode').textContent === 'disarmed'")
    page.wait_for_function("!document.getElementById('message').textContent.includes('FAULT')")
    assert "camera silent" not in page.text_content("#mode-reason")


def test_parameter_change_applies_and_a_bad_value_is_shown_at_its_field(page, server):
    base, runtime, _ = server
    _login(page)
    page.wait_for_selector("#param-pid_kp")
    page.fill("#param-pid_kp", "1.5")
    page.click("#params-apply")
    page.wait_for_selector("#params-status:text('applied')")
    assert httpx.get(f"{base}/api/params").json()["pid_kp"] == 1.5
    page.fill("#param-pid_kp", "99")
    page.click("#params-apply")
    page.wait_for_selector("#param-pid_kp-error:text('less than or equal to 10')")
    assert page.get_attribute("#param-pid_kp", "aria-invalid") == "true"
    assert "422" in page.text_content("#params-status")
    assert httpx.get(f"{base}/api/params").json()["pid_kp"] == 1.5
    assert runtime.params.pid_kp == 1.5


def test_estop_works_without_logging_in(page, server):
    page.click("#login-cancel")
    page.click("#btn-estop")
    page.wait_for_function("document.getElementById('mode').textContent === 'e-stopped'")
    _, runtime, _ = server
    assert runtime.state().mode.value == "e-stopped"
    runtime.reset()


def test_a_recording_downloads_from_the_table(page, server):
    base, runtime, _ = server
    _ready(runtime)
    _login(page)
    page.click("#btn-arm")
    page.wait_for_function("document.getElementById('mode').textContent !== 'disarmed'")
    page.click("#btn-throw")
    page.wait_for_timeout(1500)
    page.click("#btn-disarm")
    page.wait_for_function("document.getElementById('mode').textContent === 'disarmed'")
    deadline = time.monotonic() + 10
    while not httpx.get(f"{base}/api/recordings").json() and time.monotonic() < deadline:
        time.sleep(0.2)
    page.click("#rec-refresh")
    rec_id = httpx.get(f"{base}/api/recordings").json()[0]["id"]
    # a locator, not an element handle: the table may be rebuilt between finding and clicking
    link = page.locator(f"#rec-rows a[href='/api/recordings/{rec_id}']")
    link.wait_for(timeout=10000)
    assert link.text_content() == "download"
    with page.expect_download() as info:
        link.click()
    download = info.value
    assert download.suggested_filename.endswith(".mcap")
    data = Path(download.path()).read_bytes()
    assert data.startswith(MCAP_MAGIC)
    assert len(data) == len(httpx.get(f"{base}/api/recordings/{rec_id}").content)


@pytest.mark.slow  # software WebGL: 20 s alone, 45 s in the suite on 2 cores (make test-all)
def test_screenshot_of_the_dashboard(page_3d, tmp_path):
    """Not a pixel comparison: the page renders with every panel present and no script error,
    the 3D view drawing under the page's real content security policy."""
    page = page_3d
    _login(page)
    page.wait_for_selector("#health-line:has-text('RSI')")  # telemetry arrived
    # the embedded 3D view really is viser, drawing into its canvas
    page.frame_locator("#view3d").locator("canvas").first.wait_for(timeout=20000)
    for panel in (
        "#view3d",
        "#plot-height",
        "#params-fields .field",
        "#rec-rows",
        "#cal-camera option",
    ):
        assert page.query_selector(panel) is not None, panel
    shot = tmp_path / "dashboard.png"
    page.screenshot(path=str(shot), full_page=True)
    assert shot.stat().st_size > 10_000


def test_calibration_steps_upload_an_image_and_run_the_dead_time_experiment(page, server, tmp_path):
    import cv2
    import numpy as np

    _ready(server[1])
    _login(page)
    img = np.random.default_rng(0).integers(0, 255, (48, 64), dtype=np.uint8)
    path = tmp_path / "board.png"
    cv2.imwrite(str(path), img)
    page.wait_for_selector("#cal-camera option", state="attached")
    page.select_option("#cal-camera", "right")
    page.set_input_files("#cal-file", str(path))
    page.click("#cal-upload")
    page.wait_for_selector("#cal-images li:has-text('right-')")
    page.fill("#cal-steps", "2")
    page.click("#cal-deadtime")
    # 2 steps take a few seconds on a quiet machine; the whole suite's load can make it 30+
    page.wait_for_selector("#cal-deadtime-status:has-text('done')", timeout=90000)
    assert "dead_time_s" in page.text_content("#cal-deadtime-result")
    page.fill("#cal-steps", "0")
    page.click("#cal-deadtime")
    page.wait_for_selector("#cal-deadtime-error:has-text('refused (422): steps')")
    page.wait_for_timeout(3500)  # a periodic refresh of the job line leaves the refusal shown
    assert "422" in page.text_content("#cal-deadtime-error")
    assert "done" in page.text_content("#cal-deadtime-status")


# Every rendered element of a panel (and of the header and the message bar) inside its box;
# no element whose own content spills out of it; no sideways scrolling of the page or of the
# recordings table. Returns the offenders, described.
OVERFLOWS = """() => {
  const name = (el) => el.id ? `#${el.id}` : el.tagName.toLowerCase() +
    [...el.classList].map((c) => `.${c}`).join("") + (el.textContent ? ` "${el.textContent.trim().slice(0, 30)}"` : "");
  const round = (r) => [r.left, r.top, r.right, r.bottom].map(Math.round);
  const bad = [];
  const boxes = [...document.querySelectorAll("main > .panel"), document.getElementById("status-bar"),
    document.getElementById("message-bar")];
  for (const box of boxes) {
    const outer = box.getBoundingClientRect();
    for (const el of box.querySelectorAll("*")) {
      const r = el.getBoundingClientRect();
      if (r.width === 0 || r.height === 0) continue; // not rendered
      if (r.left < outer.left - 1 || r.right > outer.right + 1 || r.top < outer.top - 1 || r.bottom > outer.bottom + 1) {
        bad.push(`${name(box)} > ${name(el)} ${round(r)} outside ${round(outer)}`);
      }
      const css = getComputedStyle(el);
      if (["INPUT", "SELECT", "TEXTAREA"].includes(el.tagName) || css.display === "inline") continue;
      if (css.overflowX === "visible" && el.scrollWidth > el.clientWidth + 1) {
        bad.push(`${name(box)} > ${name(el)}: content ${el.scrollWidth} px wide in ${el.clientWidth} px`);
      }
    }
  }
  for (const el of document.querySelectorAll(".table-box")) {
    if (el.scrollWidth > el.clientWidth + 1) bad.push(`${name(el)}: table ${el.scrollWidth} px in ${el.clientWidth} px`);
  }
  if (document.documentElement.scrollWidth > window.innerWidth) bad.push("the page scrolls sideways");
  return bad;
}"""

# Jump to a panel through the header's link: its heading must end up below the sticky header.
JUMP = """(id) => {
  document.querySelector(`#top nav a[href='#${id}']`).click();
  const header = document.getElementById("top").getBoundingClientRect().bottom;
  const heading = document.querySelector(`#${id} h2`).getBoundingClientRect();
  return { header, heading: heading.top };
}"""

# the larger size runs with the long evaluations (make test-all): ~20 s each on 2 cores
SIZES = [(1280, 800), pytest.param(1920, 1080, marks=pytest.mark.slow)]


@pytest.fixture
def shots(tmp_path):
    folder = Path(os.environ.get("JUGGLER_SCREENSHOTS") or tmp_path)
    folder.mkdir(parents=True, exist_ok=True)
    return folder


def _check_layout(pg, what: str) -> None:
    bad = pg.evaluate(OVERFLOWS)
    assert not bad, f"{what}: " + "; ".join(bad[:8])


def _show(pg, panel: str, shots: Path, name: str) -> None:
    """Scroll ``panel`` into view by its header link, photograph the screen, and check that
    the header covers no heading and nothing overflows."""
    if panel != "view":
        pos = pg.evaluate(JUMP, panel)
        assert pos["heading"] >= pos["header"] - 1, f"{name}: the header covers #{panel}'s heading"
    else:
        pg.evaluate("window.scrollTo(0, 0)")
    pg.screenshot(path=str(shots / f"{name}.png"))
    _check_layout(pg, name)


CATCHABLE = {"position": [3.0, 0.0, 1.4], "velocity": [-4.2, 0.0, 2.4]}  # as in the example


def _juggle(pg, base: str) -> None:
    """Throw a catchable ball until one is caught (a loaded machine may miss one)."""
    for _ in range(3):
        r = httpx.post(f"{base}/api/sim/throw", json=CATCHABLE, headers=_auth(), timeout=10)
        assert r.status_code == 200, r.text
        pg.wait_for_function(
            "['juggling', 'lost'].includes(document.getElementById('mode').textContent)",
            timeout=20000,
        )
        if pg.text_content("#mode") == "juggling":
            return
        pg.wait_for_function("document.getElementById('mode').textContent === 'waiting'")
    raise AssertionError("three catchable throws, none caught")


def _auth() -> dict[str, str]:
    return {"Authorization": f"Bearer {TOKEN.value}"}


@pytest.mark.parametrize(("width", "height"), SIZES, ids=["1280x800", "1920x1080"])
def test_every_panel_fits_at_common_screen_sizes(browser, server, shots, width, height):
    import cv2
    import numpy as np

    base, runtime, vport = server
    make_ready(runtime)
    context = browser.new_context(viewport={"width": width, "height": height}, bypass_csp=True)
    context.route(f"http://127.0.0.1:{vport}/**", lambda route: route.abort())  # no WebGL
    pg = context.new_page()
    errors: list[str] = []
    pg.on("pageerror", lambda e: errors.append(str(e)))
    try:
        pg.goto(f"{base}/")
        # the login dialog names where the token is
        pg.wait_for_selector("#login:not([hidden])")
        assert "~/.config/juggler/token" in pg.text_content("#login")
        pg.screenshot(path=str(shots / f"{width}x{height}-login.png"))
        _login(pg)
        pg.wait_for_selector("#health-line:has-text('RSI')")
        pg.wait_for_selector("#params-fields .field")
        size = f"{width}x{height}"

        _show(pg, "view", shots, f"{size}-disarmed")
        assert pg.text_content("#mode") == "disarmed"

        pg.click("#btn-arm")
        pg.wait_for_function("document.getElementById('mode').textContent === 'waiting'")
        _juggle(pg, base)
        _show(pg, "plots", shots, f"{size}-juggling")
        # while the ball flies the prediction plot has points; the height plot's true line
        # has a break (null) wherever no ball was in play
        assert pg.evaluate(
            "plots.prediction.series.get('impact 1σ xy (mm)').points.some((p) => p[1] !== null)"
        )

        pg.click("#btn-disarm")
        pg.wait_for_function("document.getElementById('mode').textContent === 'disarmed'")
        pg.wait_for_selector("#rec-rows a:has-text('download')")  # listed once disarm returns
        _show(pg, "recordings", shots, f"{size}-recordings")

        pg.click("#btn-estop")
        pg.wait_for_function("document.getElementById('mode').textContent === 'e-stopped'")
        # why, on the badge and in the message line
        reason = pg.text_content("#mode-reason")
        assert reason and reason in pg.text_content("#message")
        assert pg.text_content("#message").startswith("E-STOPPED")
        _show(pg, "view", shots, f"{size}-fault")
        pg.click("#btn-reset")
        pg.wait_for_function("document.getElementById('mode').textContent === 'disarmed'")

        label = pg.text_content("label[for='param-t0_s']")
        assert "T₀" in label and "(s, 0–0.5)" in label and "t0_s" in label
        pg.fill("#param-pid_kp", "99")
        pg.click("#params-apply")
        pg.wait_for_selector("#param-pid_kp-error:text('less than or equal to 10')")
        _show(pg, "params", shots, f"{size}-params-error")

        img = np.random.default_rng(0).integers(0, 255, (48, 64), dtype=np.uint8)
        board = shots / "board.png"
        cv2.imwrite(str(board), img)
        pg.set_input_files("#cal-file", str(board))
        pg.click("#cal-upload")
        pg.wait_for_selector("#cal-images li")
        _show(pg, "calibration", shots, f"{size}-calibration")
    finally:
        context.close()
    assert not errors, errors


def test_api_docs_render_with_nothing_from_the_internet(browser, server):
    base, _, _ = server
    for path in ("/docs", "/redoc"):
        r = httpx.get(f"{base}{path}")
        assert re.findall(r"(?:src|href)=[\"']?(?:https?:)?//", r.text) == [], path
        # and the bundles' own requests stay on this server (ReDoc's sidebar logo would not)
        assert "img-src 'self' data:" in r.headers["content-security-policy"]
    context = browser.new_context(viewport={"width": 1280, "height": 800})
    outside: list[str] = []
    blocked: list[str] = []

    def only_local(route):
        url = route.request.url
        if url.startswith(base) or url.startswith(("data:", "blob:")):
            route.continue_()
        else:
            outside.append(url)
            route.abort()

    context.route("**/*", only_local)
    pg = context.new_page()
    pg.on(
        "console", lambda m: blocked.append(m.text) if "Content Security Policy" in m.text else None
    )
    try:
        pg.goto(f"{base}/docs")
        pg.wait_for_selector(".swagger-ui .opblock-summary-path:has-text('/api/params')")
        pg.goto(f"{base}/redoc")
        pg.wait_for_selector("h2:has-text('Patch Params')", timeout=30000)
    finally:
        context.close()
    assert outside == []
    # the policy held back nothing the pages need: at most ReDoc's logo from its maker's CDN
    assert all("cdn.redoc.ly" in text for text in blocked), blocked
