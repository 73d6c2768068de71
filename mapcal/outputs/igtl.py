"""The live OpenIGTLink stream of a run (``mapcal rehearse/run --igtl [PORT]``; docs/export.md): an
OpenIGTLink server that 3D Slicer's OpenIGTLinkIF module (or any client) connects to.

After every acquisition and every midplane-search sample it sends TRANSFORM ``ProbeToReference`` (the TCP in the
robot's Base frame, mm) and TRANSFORM ``ImageToReference`` = ProbeToReference · X (mapcal's image frame, mm, into
Base; X = the CAD image_to_tcp during the run, the calibrated one once the run is calibrated, when both are sent
once more); with ``igtl.send_image`` also IMAGE ``Image``, the linear array's thumbnail, whose own IJK matrix
maps its pixels into mapcal's image frame (mm): put it under ImageToReference to see it in place. Every
coordinate is sent as RAS (mapcal's frames are not anatomical; Slicer works in RAS).

The server binds 127.0.0.1 unless ``igtl.host`` / ``--igtl-host`` names another address. Any number of clients
may connect, come and go; each gets every message from when it connects. Messages are queued, never waited
for, so a slow or absent client never slows the run (a client that falls behind gets the newest 100).
"""

from __future__ import annotations

import collections
import select
import socketserver
import sys
import threading
import time

import numpy as np

from mapcal.calibration.geometry import pose_to_transform
from mapcal.errors import InputError

FLUSH_TIMEOUT_S = 2.0  # what closing waits, at most, for the clients to take the queued messages
QUEUE_LENGTH = 100  # messages kept for a client that falls behind (the newest)


class NullStreamer:
    """No stream (``igtl.enabled`` false and no --igtl)."""

    enabled = False
    path = None
    elapsed_s = 0.0
    address = None

    def __getattr__(self, name):
        if name.startswith("log_"):
            return lambda *args, **kwargs: None
        raise AttributeError(name)

    def close(self) -> None:
        pass


class _Client(socketserver.BaseRequestHandler):
    """One connected client: sends it every message queued for it; what it sends is read and dropped; a client
    that closes or breaks its connection just leaves."""

    def handle(self) -> None:
        server, queue = self.server, collections.deque(maxlen=QUEUE_LENGTH)
        with server.cond:
            server.queues.append(queue)
        try:
            while True:
                with server.cond:
                    if not queue and not server.closing:
                        server.cond.wait(0.1)
                    batch = list(queue)
                    queue.clear()
                    if not batch and server.closing:
                        return
                if batch:
                    self.request.sendall(b"".join(batch))
                elif not _drain(self.request):
                    return
        except OSError:
            return
        finally:
            with server.cond:
                server.queues.remove(queue)


def _drain(sock) -> bool:
    """Read and drop whatever the client sent; False once it has closed the connection."""
    while select.select([sock], [], [], 0)[0]:
        if not sock.recv(65536):
            return False
    return True


class _Server(socketserver.ThreadingTCPServer):
    """A TCP server that hands every message (bytes, an OpenIGTLink message packed by pyigtl) to every connected
    client, each in its own thread; started at once."""

    allow_reuse_address = True
    daemon_threads = True

    def __init__(self, host: str, port: int):
        self.queues: list[collections.deque] = []
        self.cond = threading.Condition()
        self.closing = False
        super().__init__((host, port), _Client)
        threading.Thread(target=self.serve_forever, kwargs={"poll_interval": 0.05}, daemon=True).start()

    def send(self, data: bytes) -> None:
        with self.cond:
            for queue in self.queues:
                queue.append(data)
            self.cond.notify_all()

    def n_clients(self) -> int:
        with self.cond:
            return len(self.queues)

    def close(self, timeout_s: float) -> None:
        """Let the clients take what is queued (up to ``timeout_s``), then stop listening."""
        with self.cond:
            self.closing = True
            self.cond.notify_all()
        deadline = time.monotonic() + timeout_s
        while self.n_clients() and time.monotonic() < deadline:
            time.sleep(0.01)
        self.shutdown()
        self.server_close()


class IgtlStreamer:
    """Sends a run's poses (and thumbnails) to OpenIGTLink clients; called at the protocol's edges like the
    rerun recorder (mapcal.outputs.fanout). ``image_to_tcp`` (4, 4, mm) is the CAD X; ``pixel_to_image`` (4, 4) maps
    thumbnail pixels to image mm (mapcal.outputs.export.thumbnail_geometry)."""

    enabled = True
    path = None

    def __init__(self, host: str, port: int, image_to_tcp: np.ndarray, pixel_to_image: np.ndarray, *,
                 send_image: bool, sequence_cfg):
        try:
            self.server = _Server(host, port)
        except OSError as exc:
            raise InputError(f"--igtl: cannot listen on {host}:{port} ({exc.strerror or exc}); choose another port "
                             "(--igtl PORT) or stop the program that uses it") from None
        self.address = f"{host}:{port}"
        self.image_to_tcp = np.asarray(image_to_tcp, float)
        self.pixel_to_image = np.asarray(pixel_to_image, float)
        self.send_image, self.sequence_cfg = send_image, sequence_cfg
        self.elapsed_s = 0.0
        self.n_sent = 0
        self._last_pose = None
        self._closed = False

    # -- messages
    def _queue(self, message) -> None:
        self.server.send(message.pack())
        self.n_sent += 1

    def send_pose(self, tcp_pose, image=None) -> None:
        """ProbeToReference and ImageToReference (mm) for a TCP pose (m, rotation vector, Base), then the
        thumbnail ``image`` (rows, columns) uint8 if given."""
        import pyigtl

        t0 = time.perf_counter()
        probe_to_reference = pose_to_transform(np.array(tcp_pose, float))  # a copy: scipy refuses read-only arrays
        now = time.time()
        self._queue(pyigtl.TransformMessage(probe_to_reference, timestamp=now, device_name="ProbeToReference"))
        self._queue(pyigtl.TransformMessage(probe_to_reference @ self.image_to_tcp, timestamp=now,
                                            device_name="ImageToReference"))
        if image is not None and self.send_image:
            self._queue(pyigtl.ImageMessage(np.asarray(image, np.uint8)[None], ijk_to_world_matrix=self.pixel_to_image,
                                            world_coordinate_system="ras", timestamp=now, device_name="Image"))
        self._last_pose = np.asarray(tcp_pose, float)
        self.elapsed_s += time.perf_counter() - t0

    def _thumbnail(self, data):
        if not self.send_image or data is None:
            return None
        from mapcal.outputs.sequence import thumbnail

        return thumbnail(data.rf[0], self.sequence_cfg.decimation, self.sequence_cfg.range_db)

    # -- protocol edges (the rerun recorder's signatures)
    def log_midplane_sample(self, arm, offset_mm, amplitude, data, seg) -> None:
        self.send_pose(arm.get_actual_tcp_pose(), self._thumbnail(data))

    def log_acquisition(self, acq, data, seg, arm=None) -> None:
        self.send_pose(acq.tcp_pose, acq.thumbnail if acq.thumbnail is not None else self._thumbnail(data))

    def log_calibration(self, result, summary, obs, acquisition_index) -> None:
        """From now on ImageToReference uses the calibrated X; sent once more at the last pose."""
        self.image_to_tcp = np.asarray(result.image_to_tcp, float)
        if self._last_pose is not None:
            self.send_pose(self._last_pose)

    def log_plan(self, plan, midplane) -> None:
        pass

    def log_recorded(self, acquisitions, midplane=None) -> None:
        pass

    def log_truth(self, truth) -> None:
        pass

    def close(self) -> None:
        """Give the connected clients up to FLUSH_TIMEOUT_S to take the queued messages, then stop the server."""
        if not self._closed:
            self._closed = True
            self.server.close(FLUSH_TIMEOUT_S)


def _port(text) -> int | None:
    if text is None or text == "":
        return None
    try:
        port = int(text)
    except ValueError:
        port = -1
    if not 1 <= port <= 65535:
        raise InputError(f"--igtl takes a TCP port, an integer in [1, 65535], got {text!r}")
    return port


def open_streamer(config, port_arg=None, host_arg=None):
    """The stream of this session: an IgtlStreamer if ``igtl.enabled`` or ``--igtl [PORT]`` (``port_arg``: None
    when the option is absent, "" when given without a port), listening at once, so that a busy port is refused
    before anything moves; else a NullStreamer."""
    cfg = config.igtl
    if port_arg is None and not cfg.enabled:
        if host_arg is not None:
            raise InputError("--igtl-host names the address of the OpenIGTLink stream: give --igtl [PORT] too")
        return NullStreamer()
    from mapcal.outputs.export import pixel_to_image_mm, thumbnail_geometry
    from mapcal.probe import cad_image_to_tcp_mm

    port = _port(port_arg) or cfg.port
    host = host_arg if host_arg is not None else cfg.host
    if not host or any(c.isspace() for c in host):
        raise InputError(f"--igtl-host takes one address or host name, got {host!r}")
    streamer = IgtlStreamer(host, port, cad_image_to_tcp_mm(config), pixel_to_image_mm(thumbnail_geometry(config)),
                            send_image=cfg.send_image, sequence_cfg=config.sequence)
    print(f"OpenIGTLink: serving on {host}:{port} (ProbeToReference, ImageToReference"
          f"{', Image' if cfg.send_image else ''}); connect Slicer's OpenIGTLinkIF as a client", file=sys.stderr)
    return streamer
