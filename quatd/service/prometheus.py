"""The optional Prometheus endpoint: ``GET /metrics`` with the daemon's counters."""

from __future__ import annotations

import threading
from collections.abc import Callable
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer


def prometheus_text(snap: dict, table_id: str) -> str:
    """Prometheus text exposition of a status snapshot."""
    lab = f'table="{table_id}"'
    lines = []
    for key, value in snap["counters"].items():
        lines += [f"# TYPE quatd_{key}_total counter", f"quatd_{key}_total{{{lab}}} {value}"]
    for kind in ("sources", "stages", "sinks"):
        for idx, entry in enumerate(snap.get(kind, [])):
            drv = entry.get("driver", "")
            for key, value in entry.items():
                if isinstance(value, int | float) and not isinstance(value, bool):
                    lines.append(f'quatd_{kind[:-1]}_{key}{{{lab},index="{idx}",'
                                 f'driver="{drv}"}} {value}')
    for name in ("block_time_us", "latency_us"):
        h = snap[name]
        lines.append(f"# TYPE quatd_{name} summary")
        for q, key in (("0.5", "p50"), ("0.99", "p99"), ("0.999", "p999")):
            lines.append(f'quatd_{name}{{{lab},quantile="{q}"}} {h[key]}')
        lines.append(f"quatd_{name}_count{{{lab}}} {h['count']}")
    return "\n".join(lines) + "\n"


class MetricsServer:
    """``GET /metrics`` on ``address:port`` (127.0.0.1 by default), served from a thread."""

    def __init__(self, address: str, port: int, snapshot: Callable[[], dict],
                 table_id: str) -> None:
        outer = self

        class Handler(BaseHTTPRequestHandler):
            def do_GET(self) -> None:
                if self.path.split("?")[0] != "/metrics":
                    self.send_error(404)
                    return
                body = prometheus_text(outer.snapshot(), outer.table_id).encode()
                self.send_response(200)
                self.send_header("Content-Type", "text/plain; version=0.0.4")
                self.send_header("Content-Length", str(len(body)))
                self.end_headers()
                self.wfile.write(body)

            def log_message(self, *args: object) -> None:
                pass

        self.snapshot = snapshot
        self.table_id = table_id
        self.httpd = ThreadingHTTPServer((address, port), Handler)
        self.httpd.daemon_threads = True
        self.thread = threading.Thread(target=self.httpd.serve_forever, name="metrics",
                                       daemon=True)

    @property
    def port(self) -> int:
        return self.httpd.server_address[1]

    def start(self) -> None:
        self.thread.start()

    def close(self) -> None:
        self.httpd.shutdown()
        self.httpd.server_close()
