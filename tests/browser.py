"""Drive a viser app's GUI from headless Chromium (Playwright), for pytest.

Typical use::

    from tests.browser import open_viser_page, require_chromium, set_slider, viser_server

    def test_something():
        require_chromium()                      # pytest.skip when there is no browser
        with viser_server() as server:
            handle = server.gui.add_slider("gain", min=0.0, max=1.0, step=0.1, initial_value=0.5)
            with open_viser_page(server) as session:
                set_slider(session.page, "gain", 0.8, handle=handle)
                img = session.client.get_render(240, 320, timeout=30)

How the viser 1.1.1 client lays out its DOM (what the helpers rely on; check here first
if a viser upgrade breaks them):

* the control panel is ``[data-testid="floating-panel"]`` (set on the floating window
  or the dock leaf that holds it); its title reads "Connected" once the websocket is up
  (unless the server was given a ``label``);
* a labelled input renders ``<label for="{uuid}">{label}</label>`` inside a Mantine
  ``Flex`` row (``div.mantine-Flex-root``), and the control itself carries ``id={uuid}``
  (the GUI handle's ``handle._impl.uuid``):

  - slider: ``div.mantine-Slider-root#uuid`` (not labelable, so Playwright's
    ``get_by_label`` cannot see it); its thumb is ``[role=slider]`` with
    ``aria-valuenow/min/max``; the companion number box is the row's
    ``input.mantine-NumberInput-input`` (with a generated ``mantine-…`` id);
  - number: ``input.mantine-NumberInput-input#uuid``;
  - dropdown: Mantine ``Select``, ``input[role=combobox]#uuid`` (searchable); clicking it
    opens a portal ``[role=listbox]`` (referenced by the input's ``aria-controls`` while
    open) of ``[role=option]`` entries whose ``value`` attribute is the option string.
    Other, hidden Select listboxes (viser's own settings) live in the same portal;
  - checkbox: ``input[type=checkbox]#uuid`` (Mantine Checkbox);
  - button: ``button#uuid`` (no ``<label>``; the text is in ``span.mantine-Button-label``);
  - markdown: plain Mantine ``Text``/``Title``/``List`` elements with no id or test hook;
    find them by their text;
  - folder: a bordered ``.mantine-Paper-root`` whose header, another ``.mantine-Paper-root``,
    holds just the label text and toggles it on click; a collapsed folder's controls
    stay in the DOM but hidden.
* the three.js canvas is ``canvas[data-engine^="three.js"]``; it fades in (inline
  ``opacity`` < 1) for a moment after connecting.
* notifications (e.g. viser's "Software WebGL rendering detected", ``#webgl-software-rendering``)
  are ``.mantine-Notifications-root`` overlays, top-left.

Server side, a client only appears in ``server.get_clients()`` after its first camera
message, i.e. once the canvas and camera controls are up.

Pitfalls met while building this:

* never leave an input with Tab: focus lands on the next control, and a focused Mantine
  Select opens its dropdown, whose portal then intercepts every later click;
* a GUI handle casts browser values to the type of its initial value: an ``int``
  initial value turns a typed 7.5 into 7 server-side;
* viser silently binds port+1, +2... if the requested port is taken: build URLs from
  ``server.get_port()`` (server_url does);
* the client's adaptive pixel ratio changes a few seconds after connecting, so thin
  world-space lines can shrink to faint anti-aliased pixels in renders: count colour
  pixels leniently, or draw test geometry with screen-space thickness;
* Playwright's sync API runs one ``sync_playwright()`` per thread: for several pages at
  once, launch_chromium() once and pass ``browser=`` to open_viser_page.
"""

from __future__ import annotations

import contextlib
import math
import os
import re
import shutil
import socket
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any, Callable, Iterator

import numpy as np

if TYPE_CHECKING:  # Playwright / viser are imported lazily so this module imports without them.
    import viser
    from playwright.sync_api import Browser, Locator, Page

DEFAULT_CHROMIUM = "/usr/bin/chromium"

# Software WebGL on 2 cores is slow; everything waits in tens of seconds. Scale with
# VISTA_BROWSER_TIMEOUT (seconds) on slower machines.
DEFAULT_TIMEOUT_S = float(os.environ.get("VISTA_BROWSER_TIMEOUT", "30"))

CHROMIUM_FLAGS: tuple[str, ...] = (
    "--headless",
    "--no-sandbox",  # we run as root in CI
    "--disable-gpu",
    "--disable-quic",
    "--no-first-run",
    "--disable-background-networking",
    "--disable-component-update",
    "--disable-sync",
    # WebGL2 through ANGLE on SwiftShader (CPU). The legacy --use-gl=swiftshader gives
    # no WebGL2 context at all, which three.js (and so viser) needs.
    "--use-angle=swiftshader",
    "--enable-unsafe-swiftshader",
    # Containers often mount a 64 MB /dev/shm; Chromium then crashes on shared images.
    "--disable-dev-shm-usage",
)

# Hide overlays (notifications) while taking screenshots; nothing in the page changes.
_SCREENSHOT_CSS = ".mantine-Notifications-root { display: none !important; }"


# --------------------------------------------------------------------------- browser


def chromium_path() -> str | None:
    """The Chromium executable to use: $VISTA_CHROMIUM if set, else /usr/bin/chromium;
    None when that file is not an executable."""
    path = os.environ.get("VISTA_CHROMIUM") or DEFAULT_CHROMIUM
    if os.path.isfile(path) and os.access(path, os.X_OK):
        return path
    found = shutil.which(path) if os.sep not in path else None
    return found


def require_chromium() -> str:
    """Chromium's path, or pytest.skip (with a reason) when it or Playwright is missing."""
    import pytest

    path = chromium_path()
    if path is None:
        where = os.environ.get("VISTA_CHROMIUM") or DEFAULT_CHROMIUM
        pytest.skip(f"no Chromium at {where} (apt-get install chromium, or set VISTA_CHROMIUM)")
    try:
        import playwright.sync_api  # noqa: F401
    except ImportError:
        pytest.skip("the playwright Python package is not installed")
    return path


@dataclass
class BrowserSession:
    """What open_viser_page yields: the page, the viser client it became (when the
    server was given), and the console / page errors seen so far."""

    page: "Page"
    browser: "Browser"
    client: "viser.ClientHandle | None" = None
    console: list[str] = field(default_factory=list)
    page_errors: list[str] = field(default_factory=list)


@contextlib.contextmanager
def launch_chromium(executable_path: str | None = None, extra_args: tuple[str, ...] = ()) -> Iterator["Browser"]:
    """Launch headless Chromium (Debian's, not Playwright's download) and close it after."""
    from playwright.sync_api import sync_playwright

    exe = executable_path or chromium_path()
    if exe is None:
        raise FileNotFoundError("no Chromium found; see chromium_path()")
    with sync_playwright() as pw:
        browser = pw.chromium.launch(
            executable_path=exe,
            headless=True,
            args=[*CHROMIUM_FLAGS, *extra_args],
            timeout=DEFAULT_TIMEOUT_S * 1000,
        )
        try:
            yield browser
        finally:
            browser.close()


@contextlib.contextmanager
def open_viser_page(
    target: "viser.ViserServer | str",
    *,
    server: "viser.ViserServer | None" = None,
    viewport: tuple[int, int] = (1280, 720),
    wait_for: str | None = None,
    timeout_s: float = DEFAULT_TIMEOUT_S,
    executable_path: str | None = None,
    browser: "Browser | None" = None,
) -> Iterator[BrowserSession]:
    """Open a viser app in headless Chromium and wait until it is usable.

    ``target`` is a running ViserServer (its URL is used, and it is also ``server``) or a
    URL. Waits until the page's websocket is connected, the control panel is visible,
    the canvas has faded in, and -- when a server is known -- the server has registered
    this page as a new client (``session.client``). ``wait_for``: a label or text that
    must also be visible (e.g. a control the test needs). Reuses ``browser`` when given
    (one Chromium for many pages), else launches and closes its own.
    """
    if isinstance(target, str):
        url = target
    else:
        server = target
        url = server_url(target)
    if browser is None:
        with launch_chromium(executable_path) as own:
            with open_viser_page(url, server=server, viewport=viewport, wait_for=wait_for,
                                 timeout_s=timeout_s, browser=own) as session:
                yield session
        return

    context = browser.new_context(viewport={"width": viewport[0], "height": viewport[1]})
    context.set_default_timeout(timeout_s * 1000)
    page = context.new_page()
    session = BrowserSession(page=page, browser=browser)
    page.on("console", lambda m: session.console.append(f"{m.type}: {m.text}"))
    page.on("pageerror", lambda e: session.page_errors.append(str(e)))
    known = set(server.get_clients()) if server is not None else set()
    try:
        page.goto(url, wait_until="domcontentloaded", timeout=timeout_s * 1000)
        session.client = wait_for_viser(page, server=server, known_clients=known,
                                        wait_for=wait_for, timeout_s=timeout_s)
        yield session
    finally:
        context.close()


def wait_for_viser(
    page: "Page",
    *,
    server: "viser.ViserServer | None" = None,
    known_clients: set[int] = frozenset(),  # type: ignore[assignment]
    wait_for: str | None = None,
    timeout_s: float = DEFAULT_TIMEOUT_S,
) -> "viser.ClientHandle | None":
    """Block until viser's client is connected and its GUI panel is visible.

    Returns the page's ClientHandle when ``server`` is given (the first client id not in
    ``known_clients``)."""
    deadline = time.monotonic() + timeout_s
    ms = lambda: max(1.0, (deadline - time.monotonic()) * 1000)  # noqa: E731
    client = None
    if server is not None:
        def new_client():
            fresh = {k: v for k, v in server.get_clients().items() if k not in known_clients}
            return fresh[max(fresh)] if fresh else None
        client = wait_until(new_client, timeout_s, message="viser server never saw the page connect")
    panel = page.locator('[data-testid="floating-panel"]')
    panel.first.wait_for(state="visible", timeout=ms())
    # The DisconnectedGate dims and blocks the GUI until the websocket is up.
    page.wait_for_function(
        r"""() => { const h = document.querySelector('[data-testid="floating-panel-handle"]');
                   return h !== null && !/^(Connecting\.\.\.|Inactive)$/.test(h.innerText.trim()); }""",
        timeout=ms(),
    )
    page.wait_for_function(
        """() => { const c = document.querySelector('canvas[data-engine^="three.js"]');
                   return c !== null && c.width > 0 && getComputedStyle(c).opacity === '1'; }""",
        timeout=ms(),
    )
    if wait_for is not None:
        gui_text(page, wait_for).wait_for(state="visible", timeout=ms())
    return client


# --------------------------------------------------------------------------- server


def free_port(host: str = "127.0.0.1") -> int:
    """A TCP port that was free a moment ago (the OS picks it)."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind((host, 0))
        return s.getsockname()[1]


def server_url(server: "viser.ViserServer") -> str:
    # get_port() is the port actually bound: viser silently tries port+1, +2, ... when the
    # requested one is taken, so never build the URL from the port you asked for.
    return f"http://{server.get_host()}:{server.get_port()}/"


@contextlib.contextmanager
def viser_server(
    port: int | None = None,
    host: str = "127.0.0.1",
    setup: Callable[["viser.ViserServer"], Any] | None = None,
) -> Iterator["viser.ViserServer"]:
    """A ViserServer on host:port (a free port by default), serving from its own
    background thread; stopped on exit. ``setup(server)`` runs before yielding."""
    import viser

    server = viser.ViserServer(host=host, port=port if port is not None else free_port(host), verbose=False)
    try:
        if setup is not None:
            setup(server)
        yield server
    finally:
        server.stop()


# --------------------------------------------------------------------------- waiting


def wait_until(predicate: Callable[[], Any], timeout_s: float = DEFAULT_TIMEOUT_S,
               interval_s: float = 0.05, message: str = "condition not met") -> Any:
    """Poll ``predicate`` until it returns something truthy (returned); TimeoutError after."""
    deadline = time.monotonic() + timeout_s
    while True:
        value = predicate()
        if value:
            return value
        if time.monotonic() > deadline:
            raise TimeoutError(f"{message} (after {timeout_s:.0f} s)")
        time.sleep(interval_s)


def _same(a: Any, b: Any) -> bool:
    if isinstance(a, (int, float)) and isinstance(b, (int, float)):
        return math.isclose(float(a), float(b), rel_tol=1e-9, abs_tol=1e-9)
    return a == b


def wait_for_server_value(handle: Any, expected: Any, timeout_s: float = DEFAULT_TIMEOUT_S) -> None:
    """Wait until a viser GUI handle's server-side value equals ``expected``.
    (The value is set before the on_update callbacks run, on viser's thread pool: wait on
    the callback's own effect when that is what matters.)"""
    wait_until(lambda: _same(handle.value, expected), timeout_s,
               message=f"server value of {handle.label!r} stayed {handle.value!r}, expected {expected!r}")


# --------------------------------------------------------------------------- finding controls


def _scope(page: "Page", within: "Locator | None") -> "Page | Locator":
    return within if within is not None else page


def _exact(text: str) -> re.Pattern[str]:
    """Whole-text match (Playwright's has_text= with a str is a case-insensitive substring)."""
    return re.compile(r"^\s*" + re.escape(text) + r"\s*$")


def gui_label(page: "Page", label: str, *, within: "Locator | None" = None) -> "Locator":
    """The visible ``<label>`` element whose text is exactly ``label``."""
    exact = _exact(label)
    return _scope(page, within).locator("label").filter(has_text=exact).locator("visible=true").first


def gui_control(page: "Page", label: str, *, within: "Locator | None" = None,
                timeout_s: float = DEFAULT_TIMEOUT_S) -> "Locator":
    """The element carrying the viser uuid for the labelled input (slider root, number or
    combobox input, ...). Buttons have no <label>: see gui_button."""
    lab = gui_label(page, label, within=within)
    lab.wait_for(state="visible", timeout=timeout_s * 1000)
    uuid = lab.get_attribute("for")
    if not uuid:
        raise LookupError(f"label {label!r} is not tied to a control")
    return page.locator(f'[id="{uuid}"]')


def gui_control_by_handle(page: "Page", handle: Any) -> "Locator":
    """The DOM element of a viser GUI handle (any type, buttons included), by its uuid."""
    return page.locator(f'[id="{handle._impl.uuid}"]')


def gui_row(page: "Page", label: str, *, within: "Locator | None" = None) -> "Locator":
    """The label + input row of a labelled control."""
    return gui_label(page, label, within=within).locator(
        "xpath=ancestor::div[contains(concat(' ', @class, ' '), ' mantine-Flex-root ')][1]")


def gui_button(page: "Page", label: str, *, within: "Locator | None" = None) -> "Locator":
    """A visible GUI button by its text."""
    exact = _exact(label)
    return (_scope(page, within).locator("button")
            .filter(has=page.locator(".mantine-Button-label", has_text=exact))
            .locator("visible=true").first)


def gui_text(page: "Page", text: str | re.Pattern[str], *, within: "Locator | None" = None) -> "Locator":
    """The smallest visible element whose text contains ``text`` (str: case-sensitive
    substring; or a compiled regex)."""
    pattern = re.compile(re.escape(text)) if isinstance(text, str) else text
    return _scope(page, within).get_by_text(pattern).locator("visible=true").first


def gui_folder(page: "Page", label: str, *, within: "Locator | None" = None) -> "Locator":
    """A folder's clickable header (a Mantine Paper whose own text is the label)."""
    exact = _exact(label)
    return _scope(page, within).locator(".mantine-Paper-root").filter(has_text=exact).locator("visible=true").first


# --------------------------------------------------------------------------- acting


def set_number(page: "Page", label: str, value: float, *, handle: Any = None,
               within: "Locator | None" = None, timeout_s: float = DEFAULT_TIMEOUT_S) -> None:
    """Type ``value`` into a number input (GuiNumber) like a user: click, select all, type,
    Enter, blur (Mantine clamps to min/max on blur). Waits for the server when ``handle``."""
    box = gui_control(page, label, within=within, timeout_s=timeout_s)
    _type_number(box, value)
    if handle is not None:
        wait_for_server_value(handle, value, timeout_s)


def _type_number(box: "Locator", value: float) -> None:
    box.click()
    box.press("ControlOrMeta+a")
    box.press_sequentially(_fmt(value), delay=20)
    box.press("Enter")
    # Blur in place (Mantine clamps on blur). Not Tab: that focuses the next control,
    # and a Select opens its dropdown on focus, which then swallows later clicks.
    box.blur()


def _fmt(value: float) -> str:
    return np.format_float_positional(float(value), trim="-")


def set_checkbox(page: "Page", label: str, checked: bool, *, handle: Any = None,
                 within: "Locator | None" = None, timeout_s: float = DEFAULT_TIMEOUT_S) -> None:
    """Click a checkbox until it is ``checked``; waits for the server when ``handle``."""
    gui_control(page, label, within=within, timeout_s=timeout_s).set_checked(checked, timeout=timeout_s * 1000)
    if handle is not None:
        wait_for_server_value(handle, checked, timeout_s)


def open_folder(page: "Page", folder: str, child_label: str, *, within: "Locator | None" = None,
                timeout_s: float = DEFAULT_TIMEOUT_S) -> None:
    """Make ``child_label`` (a control's label, or a button's text) visible by clicking
    the header of its collapsed ``folder``; no-op when it already shows."""
    def child() -> "Locator":
        exact = _exact(child_label)
        scope = _scope(page, within)
        return scope.locator("label, .mantine-Button-label").filter(has_text=exact).locator("visible=true")
    if child().count() == 0:
        gui_folder(page, folder, within=within).click(timeout=timeout_s * 1000)
    child().first.wait_for(state="visible", timeout=timeout_s * 1000)


def set_slider(page: "Page", label: str, value: float, *, method: str = "type", handle: Any = None,
               within: "Locator | None" = None, timeout_s: float = DEFAULT_TIMEOUT_S) -> None:
    """Move a slider to ``value`` from the browser.

    method="type": type into the slider's companion number box (exact; the value is
    truncated to the slider's precision). method="keyboard": focus the thumb and press
    ArrowRight/ArrowLeft one step at a time until aria-valuenow reaches ``value`` (must be
    on the step grid). Waits until the server sees ``value`` when ``handle`` is given.
    """
    root = gui_control(page, label, within=within, timeout_s=timeout_s)
    if method == "type":
        _type_number(gui_row(page, label, within=within).locator("input.mantine-NumberInput-input").first, value)
    elif method == "keyboard":
        thumb = root.locator('[role="slider"]')
        thumb.focus()
        deadline = time.monotonic() + timeout_s
        last = None
        while True:
            now = float(thumb.get_attribute("aria-valuenow"))
            if math.isclose(now, value, rel_tol=1e-9, abs_tol=1e-9):
                break
            if last is not None and math.isclose(now, last) or time.monotonic() > deadline:
                raise ValueError(f"slider {label!r} stuck at {now} on the way to {value} (off the step grid?)")
            last = now
            thumb.press("ArrowRight" if value > now else "ArrowLeft")
            # Overshoot means value is between two steps.
            after = float(thumb.get_attribute("aria-valuenow"))
            if (after - value) * (now - value) < 0 and not math.isclose(after, value, abs_tol=1e-9):
                raise ValueError(f"slider {label!r} steps over {value} ({now} -> {after})")
    else:
        raise ValueError(f"unknown method {method!r}")
    if handle is not None:
        wait_for_server_value(handle, value, timeout_s)


def select_dropdown(page: "Page", label: str, option: str, *, handle: Any = None,
                    within: "Locator | None" = None, timeout_s: float = DEFAULT_TIMEOUT_S) -> None:
    """Open a dropdown (Mantine Select) and click ``option``. Waits until the input shows
    it, and until the server has it when ``handle`` is given."""
    box = gui_control(page, label, within=within, timeout_s=timeout_s)
    box.click()
    page.wait_for_function("el => el.getAttribute('aria-expanded') === 'true' && el.getAttribute('aria-controls')",
                           arg=box.element_handle(), timeout=timeout_s * 1000)
    listbox = page.locator(f'[id="{box.get_attribute("aria-controls")}"]')
    exact = _exact(option)
    listbox.get_by_role("option").filter(has_text=exact).first.click()
    page.wait_for_function("([el, v]) => el.value === v && el.getAttribute('aria-expanded') !== 'true'",
                           arg=[box.element_handle(), option], timeout=timeout_s * 1000)
    box.blur()
    if handle is not None:
        wait_for_server_value(handle, option, timeout_s)


def click_button(page: "Page", label: str, *, within: "Locator | None" = None,
                 timeout_s: float = DEFAULT_TIMEOUT_S) -> None:
    """Click a GUI button by its text. (The server's value goes True; wait on the
    on_click callback's effect to know it ran.)"""
    gui_button(page, label, within=within).click(timeout=timeout_s * 1000)


def read_text(page: "Page", text: str | re.Pattern[str], *, within: "Locator | None" = None,
              timeout_s: float = DEFAULT_TIMEOUT_S) -> str:
    """The text of the markdown block (paragraph, heading, list item, cell...) containing
    ``text``; waits for it to appear."""
    el = gui_text(page, text, within=within)
    el.wait_for(state="visible", timeout=timeout_s * 1000)
    return el.evaluate(
        "el => (el.closest('p,li,h1,h2,h3,h4,h5,h6,td,th,pre,blockquote') ?? el).innerText.trim()")


def wait_for_text(page: "Page", text: str | re.Pattern[str], *, within: "Locator | None" = None,
                  timeout_s: float = DEFAULT_TIMEOUT_S) -> str:
    """Wait until some visible element's text contains ``text``; return read_text of it."""
    return read_text(page, text, within=within, timeout_s=timeout_s)


def screenshot(page: "Page", path: str | os.PathLike[str], *, hide_notifications: bool = True,
               full_page: bool = False) -> Path:
    """Write a PNG of the page to ``path`` (parents created) and return the path."""
    out = Path(path)
    out.parent.mkdir(parents=True, exist_ok=True)
    page.screenshot(path=str(out), full_page=full_page, animations="disabled",
                    style=_SCREENSHOT_CSS if hide_notifications else None)
    return out


# --------------------------------------------------------------------------- renders


def render_scene(client: "viser.ClientHandle", height: int = 240, width: int = 320,
                 timeout_s: float = DEFAULT_TIMEOUT_S) -> np.ndarray:
    """The client's view of the scene from its current camera, as an (H, W, 3) uint8 RGB
    array (viser's client.get_render, with a timeout so a stuck browser fails the test)."""
    return client.get_render(height, width, timeout=timeout_s)


def is_blank(image: np.ndarray) -> bool:
    """True when every pixel has the same colour."""
    flat = np.asarray(image).reshape(-1, np.asarray(image).shape[-1])
    return bool((flat == flat[0]).all())
