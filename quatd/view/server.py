"""``quatd view --config F [--listen 127.0.0.1:8088]``: the live view's web server.

aiohttp, because one well-kept package gives the HTTP server and WebSockets together (no
ASGI server beside it) and runs in this process's own event loop.  It serves one page
(``quatd/view/static/``: plain HTML, JavaScript and canvas, nothing fetched from the network)
and pushes ``Feed.update`` to each open page up to 30 times a second over ``/ws`` (only the
rows the page does not have yet); ``/api/latest`` gives the same document once without rows
(``?traces=1``: with every row held), for scripts and tests.  It binds 127.0.0.1 unless
told otherwise and changes nothing in the daemon: it reads the daemon's udp sinks and its
control socket.

A page that stops reading does not make the server queue: a page asks for each next push
as it takes one (``next``), so at most ``IN_FLIGHT`` are on their way to it and a slow page
gets fewer (``skipped`` counts those it was not ready for); one that never asks again is
closed by the WebSocket heartbeat.  Clients that misbehave are bounded as the
daemon's metrics endpoint bounds its own (``ConnectionGate``; aiohttp alone holds a
connection that never sends a whole request for an hour, and ~1 000 of them take every
descriptor of the process):

* a connection that has not sent a whole request ``READ_TIMEOUT_S`` after it opened is
  closed (``timeouts``); an idle keep-alive one a second later (aiohttp's own timer);
* at most ``MAX_PENDING`` connections may be waiting for their request at once: one more
  closes the oldest of them (``evicted``), so a flood of half-sent requests cannot keep a
  page out (a browser sends its request at once);
* at most ``MAX_CONNECTIONS`` connections are open, pages included: one more is accepted
  and closed at once (``refused``);
* a request's line and header fields are capped (``MAX_LINE``, ``MAX_HEADERS``).

Every one is counted (``server`` in the pushed document) and logged, throttled.
"""

from __future__ import annotations

import asyncio
import contextlib
import json
import logging
import time
from importlib import resources
from typing import Any

from quatd.stream.status import Status
from quatd.stream.support import throttled
from quatd.view.feed import Feed

log = logging.getLogger("quatd.view")

#: pushes a second to each page
PUSH_HZ = 30.0
#: pushes on their way to a page at most (it asks for each next one as it takes one: two
#: hide the round trip of the asking, at 30 a second, on a busy host)
IN_FLIGHT = 2
#: seconds a connection may take to send its whole request
READ_TIMEOUT_S = 2.0
#: connections waiting for their request at most (one more closes the oldest)
MAX_PENDING = 32
#: connections open at most, pages included (one more is closed at once)
MAX_CONNECTIONS = 256
#: bytes of a request line or header field at most, and header fields at most
MAX_LINE = 4096
MAX_HEADERS = 32
#: seconds between the gate's sweeps of waiting connections
SWEEP_S = 0.25


class ConnectionGate:
    """The bounds of the module doc, over aiohttp's ``web.Server`` (its ``connections``):
    ``factory`` makes each accepted connection's protocol, ``spoke`` is told of every
    request, ``sweep`` closes the connections that took too long."""

    def __init__(self, server: Any) -> None:
        self.server = server
        #: handlers that have not sent a whole request yet → time.monotonic() at accept
        self.pending: dict[Any, float] = {}
        self.counts = {"refused": 0, "evicted": 0, "timeouts": 0}
        lost = server.connection_lost

        def connection_lost(handler: Any, exc: BaseException | None) -> None:
            self.pending.pop(handler, None)
            lost(handler, exc)

        server.connection_lost = connection_lost  # a closed connection waits no more

    def factory(self) -> Any:
        """The protocol of one new connection."""
        if len(self.server.connections) >= MAX_CONNECTIONS:
            throttled(log, self.counts, "refused", "view: %d connections open, one more "
                      "refused", MAX_CONNECTIONS)
            return _Refused()
        while len(self.pending) >= MAX_PENDING and self._close_oldest():
            pass
        handler = self.server()
        self.pending[handler] = time.monotonic()
        return handler

    def _close_oldest(self) -> bool:
        # one not connected yet is left alone: closing it before aiohttp has its transport
        # would leave the socket open
        for handler in self.pending:
            if handler.transport is not None:
                del self.pending[handler]
                handler.force_close()
                throttled(log, self.counts, "evicted", "view: %d connections waiting for "
                          "their request, the oldest closed", MAX_PENDING)
                return True
        return False

    def spoke(self, handler: Any) -> None:
        self.pending.pop(handler, None)

    def sweep(self) -> None:
        now = time.monotonic()
        for handler, opened in list(self.pending.items()):
            if now - opened >= READ_TIMEOUT_S and handler.transport is not None:
                del self.pending[handler]
                handler.force_close()
                throttled(log, self.counts, "timeouts", "view: a connection sent no whole "
                          "request in %.0f s, closed", READ_TIMEOUT_S)


class _Refused(asyncio.Protocol):
    """The protocol of a connection over ``MAX_CONNECTIONS``: closed as soon as made."""

    def connection_made(self, transport: Any) -> None:
        transport.close()


class ViewServer:
    """The page, ``/ws`` and ``/api/latest`` over a ``Feed``."""

    def __init__(self, feed: Feed, about: dict[str, Any]) -> None:
        self.feed = feed
        #: the table as configured (conventions, units, mounts), the sinks read and what
        #: their datagrams carry
        self.about = about
        self.pages = 0
        self.skipped = 0
        self.pushed = 0
        self.gate: ConnectionGate | None = None
        self.sockets: set[Any] = set()  # the pages' WebSockets, closed at stop

    def app(self) -> Any:
        from aiohttp import web

        @web.middleware
        async def spoke(request: Any, handler: Any) -> Any:
            if self.gate is not None:
                self.gate.spoke(request.protocol)
            return await handler(request)

        app = web.Application(middlewares=[spoke])
        app.router.add_get("/", self._index)
        app.router.add_get("/view.js", self._script)
        app.router.add_get("/ws", self._ws)
        app.router.add_get("/api/latest", self._latest)
        app.router.add_get("/favicon.ico", self._no_icon)  # asked by every browser
        return app

    async def _no_icon(self, request: Any) -> Any:
        from aiohttp import web

        return web.Response(status=204)

    async def _index(self, request: Any) -> Any:
        from aiohttp import web

        return web.Response(text=_static("index.html"), content_type="text/html")

    async def _script(self, request: Any) -> Any:
        from aiohttp import web

        return web.Response(text=_static("view.js"), content_type="application/javascript")

    def document(self, after: dict[str, tuple[int, int]] | None) -> dict[str, Any]:
        doc = self.feed.update(after)
        doc["about"] = self.about
        gate = self.gate
        doc["server"] = {"pages": self.pages, "skipped": self.skipped, "pushed": self.pushed,
                         **(gate.counts if gate else {}),
                         "open": len(gate.server.connections) if gate else 0,
                         "waiting": len(gate.pending) if gate else 0}
        return doc

    async def _latest(self, request: Any) -> Any:
        from aiohttp import web

        rows = request.query.get("traces", "") not in ("", "0")
        return web.json_response(self.document({} if rows else None))

    async def _ws(self, request: Any) -> Any:
        """Push to a page at most ``PUSH_HZ`` times a second and at most ``IN_FLIGHT`` it
        has not taken yet (it says ``next`` for each one it takes): a slow page gets fewer
        pushes, never a queue of them in the sockets (``skipped`` counts the pushes it was
        not ready for)."""
        from aiohttp import WSMsgType, web

        ws = web.WebSocketResponse(heartbeat=10.0)
        await ws.prepare(request)
        self.pages += 1
        self.sockets.add(ws)
        after: dict[str, tuple[int, int]] = {}  # per kind: the (epoch, id) the page has
        loop = asyncio.get_running_loop()
        interval = 1.0 / PUSH_HZ
        credit, due = IN_FLIGHT, loop.time()
        try:
            while not ws.closed:
                now = loop.time()
                if credit and now >= due:
                    doc = self.document(after)
                    for name, tr in [*doc["traces"].items(), ("flags", doc["flags"])]:
                        after[name] = (tr["epoch"], tr["last"])
                    credit -= 1
                    self.pushed += 1
                    await ws.send_str(json.dumps(doc))
                    due = max(due + interval, now)  # late: go on from now, no burst
                # a page with no credit is waited for without waking: it costs nothing
                wait = max(0.0, due - loop.time()) if credit else None
                try:
                    msg = await ws.receive(timeout=wait)
                except TimeoutError:
                    continue
                if msg.type in (WSMsgType.CLOSE, WSMsgType.CLOSING, WSMsgType.CLOSED,
                                WSMsgType.ERROR):
                    break
                if msg.type == WSMsgType.TEXT and msg.data == "next":
                    if not credit:  # the pushes due while the page was not ready
                        self.skipped += max(0, int((loop.time() - due) / interval))
                    credit = min(IN_FLIGHT, credit + 1)
        except (ConnectionError, RuntimeError):
            pass  # the page went away mid-push
        finally:
            self.pages -= 1
            self.sockets.discard(ws)
        return ws

    async def close_pages(self) -> None:
        """Say "going away" to every page (it reconnects to the next view)."""
        from aiohttp import WSCloseCode

        for ws in list(self.sockets):
            with contextlib.suppress(Exception):
                await asyncio.wait_for(ws.close(code=WSCloseCode.GOING_AWAY), 1.0)


def _static(name: str) -> str:
    return (resources.files("quatd.view") / "static" / name).read_text(encoding="utf-8")


def describe(cfg: Any, options: dict) -> tuple[list[dict[str, Any]], dict[str, Any]]:
    """The udp sinks of a configuration (address, frame) and what the page needs to know
    of what they carry: each stage channel's element labels and units, and what is computed
    but published by none of them (the page says so where its chart would be)."""
    from quatd.stream.channels import table_channels
    from quatd.stream.config import pipeline_channels

    sinks, carried, angles = [], [], False
    for i, s in enumerate(cfg.sink):
        if s.driver != "udp":
            continue
        o = options[("sink", i)]
        sinks.append({"address": o.address, "publish": o.publish,
                      "angles": o.include_angles, "channels": list(o.channels)})
        angles |= o.include_angles
        carried += [c for c in o.channels if c not in carried]
    specs = pipeline_channels(cfg, options)
    own = {c.name for c in table_channels(cfg.table.sensors, cfg.table.dtype)}
    channels = {name: {"labels": [e.split(".", 1)[1] for e in specs[name].elements()
                                  if "." in e] or [name],
                       "doc": specs[name].doc, "dtype": specs[name].dtype}
                for name in carried if name in specs}
    where = ", ".join(s["address"] for s in sinks)
    missing = []
    if not angles:
        missing.append({"name": "angles", "title": "attitude: roll, pitch, yaw",
                        "why": f"no udp sink of this configuration carries it ({where}): "
                               "add include_angles = true to one to chart it"})
    for name, spec in specs.items():
        if name not in own and name not in carried and name != "inconsistent":
            missing.append({"name": name, "title": f"{name} ({spec.doc})",
                            "why": "computed by a stage, carried by no udp sink: add "
                                   f"\"{name}\" to a sink's channels to chart it"})
    return sinks, {"channels": channels, "unpublished": missing}


def serve(config: str, listen: str = "127.0.0.1:8088", seconds: float | None = None) -> int:
    """Run the view for the daemon of ``config``; the exit code (2: the configuration,
    1: the daemon or the port)."""
    from quatd.service.control import default_socket_path, query
    from quatd.stream.config import load_config_or_log
    from quatd.wire.netaddr import parse_address

    loaded = load_config_or_log(config, log)
    if loaded is None:
        return 2
    cfg, options = loaded
    sinks, carries = describe(cfg, options)
    if not sinks:
        log.error("%s has no udp sink: the view reads the daemon's published blocks (add a "
                  "[[sink]] driver = \"udp\", e.g. address = \"239.1.2.3:9100\", which any "
                  "number of readers can share)", config)
        return 2
    ctl = cfg.daemon.control_socket or default_socket_path(cfg.table.id)
    try:
        query(ctl, timeout=2.0)
    except (OSError, ValueError) as exc:
        log.error("quatd is not running for table %r (its control socket %s: %s): start "
                  "it first (quatd run --config %s)", cfg.table.id, ctl,
                  getattr(exc, "strerror", None) or exc, config)
        return 1
    host, _, port = listen.rpartition(":")
    try:
        port_no = int(port)
        parse_address(listen)
    except ValueError:
        log.error("--listen %s: expected HOST:PORT", listen)
        return 2
    try:
        feed = Feed(sinks, cfg.table.sample_rate_hz, cfg.table.sensors, ctl)
    except OSError as exc:
        log.error("cannot read the daemon's udp sink(s) %s: %s (a unicast address is "
                  "taken by its one reader, the control loop: give the daemon a second udp "
                  "sink, multicast, for the view)", ", ".join(s["address"] for s in sinks),
                  exc.strerror or exc)
        return 1
    t = cfg.table
    about = {"table": t.id, "sensors": t.sensors, "rate_hz": t.sample_rate_hz,
             "order": t.order, "units": t.units, "angle_units": "rad (as published)",
             "gravity": t.gravity,
             "mount": [m.model_dump(exclude_none=True) for m in t.mount],
             "sinks": sinks, "decimation": feed.every, "points_per_s": feed.points_per_s,
             "status_bits": {b.name: int(b) for b in Status if b.name}, **carries}
    server = ViewServer(feed.start(), about)
    try:
        return asyncio.run(_run(server, host or "127.0.0.1", port_no, seconds))
    except OSError as exc:
        log.error("--listen %s: %s", listen, exc.strerror or exc)
        return 1
    finally:
        feed.close()


async def _run(server: ViewServer, host: str, port: int, seconds: float | None) -> int:
    import signal

    from aiohttp import web

    runner = web.AppRunner(server.app(), access_log=None, shutdown_timeout=2.0,
                           keepalive_timeout=READ_TIMEOUT_S + 1.0, max_line_size=MAX_LINE,
                           max_field_size=MAX_LINE, max_headers=MAX_HEADERS)
    await runner.setup()
    gate = server.gate = ConnectionGate(runner.server)
    loop = asyncio.get_running_loop()
    try:
        listener = await loop.create_server(gate.factory, host, port, reuse_address=False)
    except OSError:
        await runner.cleanup()
        raise
    bound = listener.sockets[0].getsockname()  # the port, when 0 was asked
    log.info("view on http://%s:%d/", bound[0], bound[1])
    print(f"view on http://{bound[0]}:{bound[1]}/", flush=True)
    stop = asyncio.Event()
    for sig in (signal.SIGTERM, signal.SIGINT):
        loop.add_signal_handler(sig, stop.set)

    async def sweep() -> None:
        while True:
            await asyncio.sleep(SWEEP_S)
            gate.sweep()

    sweeper = asyncio.ensure_future(sweep())
    with contextlib.suppress(TimeoutError):
        await asyncio.wait_for(stop.wait(), timeout=seconds)
    sweeper.cancel()
    listener.close()
    await server.close_pages()
    await runner.cleanup()
    return 0
