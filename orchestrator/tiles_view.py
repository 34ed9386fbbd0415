"""`view --tiles`: the run's 3D Tiles in CesiumJS, served on 127.0.0.1 from this machine alone
(CesiumJS from the project's own npm install, no Cesium ion, no imagery or terrain fetched).

The page (orchestrator/web/tiles.html) reads `meta.json`: the tileset's root transform, the
photos' poses in the tileset frame and one overview pose per block, for the links that fly there."""

from __future__ import annotations

import json
import threading
from functools import partial
from http.server import SimpleHTTPRequestHandler, ThreadingHTTPServer
from pathlib import Path

from core.errors import StageError

ROOT = Path(__file__).resolve().parent.parent
PAGE = Path(__file__).resolve().parent / "web" / "tiles.html"
TYPES = {".js": "text/javascript", ".mjs": "text/javascript", ".wasm": "application/wasm", ".json": "application/json"}
TYPES |= {".glb": "model/gltf-binary", ".css": "text/css", ".html": "text/html; charset=utf-8"}


class TilesViewError(StageError):
    pass


def cesium_dir() -> Path:
    """CesiumJS's built files, as `make setup` installs them (web/node_modules)."""
    d = ROOT / "web" / "node_modules" / "cesium" / "Build" / "Cesium"
    if not (d / "Cesium.js").is_file():
        raise TilesViewError(f"{d}: CesiumJS is not installed; run `make setup` (it runs npm ci in web/)")
    return d


class Handler(SimpleHTTPRequestHandler):
    """/ the page, /meta.json the poses, /tiles/* the tileset, /cesium/* CesiumJS; nothing else."""

    def __init__(self, *a, tiles: Path, cesium: Path, meta: bytes, **kw):
        self.tiles, self.cesium, self.meta = tiles, cesium, meta
        super().__init__(*a, directory=str(tiles), **kw)

    def log_message(self, *a) -> None:  # quiet: the CLI prints the address once
        pass

    def guess_type(self, path) -> str:
        return TYPES.get(Path(str(path)).suffix.lower(), super().guess_type(path))

    def _file(self, base: Path, rel: str) -> None:
        p = (base / rel).resolve()
        if base.resolve() not in p.parents or not p.is_file():
            self.send_error(404)
            return
        data = p.read_bytes()
        self.send_response(200)
        self.send_header("Content-Type", self.guess_type(p))
        self.send_header("Content-Length", str(len(data)))
        self.end_headers()
        self.wfile.write(data)

    def do_GET(self) -> None:  # noqa: N802 (the http.server name)
        path = self.path.split("?", 1)[0]
        if path in ("/", "/index.html"):
            return self._send(PAGE.read_bytes(), TYPES[".html"])
        if path == "/meta.json":
            return self._send(self.meta, TYPES[".json"])
        if path.startswith("/tiles/"):
            return self._file(self.tiles, path[len("/tiles/") :])
        if path.startswith("/cesium/"):
            return self._file(self.cesium, path[len("/cesium/") :])
        self.send_error(404)

    def _send(self, data: bytes, ctype: str) -> None:
        self.send_response(200)
        self.send_header("Content-Type", ctype)
        self.send_header("Content-Length", str(len(data)))
        self.end_headers()
        self.wfile.write(data)


def serve(tiles: Path, meta: dict, port: int = 0) -> tuple[ThreadingHTTPServer, str]:
    """Starts the server in a thread on 127.0.0.1 (`port` 0: any free one); (server, address)."""
    if not (tiles / "tileset.json").is_file():
        raise TilesViewError(
            f"{tiles / 'tileset.json'}: no tileset; run `giga-orchestrate export RUN --format 3dtiles`"
        )
    h = partial(Handler, tiles=tiles, cesium=cesium_dir(), meta=json.dumps(meta).encode())
    srv = ThreadingHTTPServer(("127.0.0.1", port), h)
    threading.Thread(target=srv.serve_forever, daemon=True).start()
    return srv, f"http://127.0.0.1:{srv.server_address[1]}/"


def read_meta(tiles: Path) -> dict:
    """The poses `export --format 3dtiles` wrote beside the tileset (viewer.json)."""
    p = tiles / "viewer.json"
    if not p.is_file():
        raise TilesViewError(f"{p}: no viewer poses; run `giga-orchestrate export RUN --format 3dtiles` first")
    try:
        return json.loads(p.read_text())
    except ValueError as e:
        raise TilesViewError(f"{p}: not JSON ({e}); export the tileset again") from None
