"""What a rig run is asked to be: a validated :class:`RigSpec` (`pdtm rig`, `rehearse`, `site`, `demo` and the
studies make one), and the config the rig's nodes get from it (:func:`rig_config`; the user's config is left
as it was: every change is a :meth:`LabConfig.replace`)."""
from __future__ import annotations

import os
import socket
import sys
from dataclasses import dataclass
from pathlib import Path
from typing import Callable

from pdtm_ros.interfaces import PLANT_TOPICS, RESULT_TOPICS, SERVO_PATHS, recorded_topics
from pdtm_ros.launch.resume import CHECKPOINT_FILE
from pdtm_ros.launch.topology import rig_processes
from pdtm_ros.params.config import ConfigError, LabConfig
from pdtm_ros.ros.compiled import unsupported
from pdtm_ros.platform.scheduling import RT_ENV, realtime_options


@dataclass(frozen=True)
class RigSpec:
    """One rig run, checked when made (ConfigError: options that do not go together, an --out in use).

    ``hosts``: ``NODE=NETNS`` placements (``lab`` = every node but the PDTC), see :mod:`.multihost`;
    ``host_shm``: shared memory between the nodes of one host (UDP between hosts all the same).
    ``plant`` 'bridge': a lab device process behind the hardware link (``link`` tcp | udp) instead of
    the emulated building and hydraulic_actuators nodes.  ``pdtc_wait``: s to wait for pdtm rig --resume
    after the PDTC died (:mod:`.resume`).  ``hold_timeout``: end the rig when the PDTC has held (paused,
    e.g. on a trip) this many s without going on — for runs with no operator (pdtm rehearse).  ``site``: a
    bound listening socket: the site_server node (OpenSees's genericClient site, pdtm site) serves it in the
    PDTC's place; ``on_ready()`` is called once the site can take the client's first step.  ``console``:
    (bind address, port) of a `pdtm console` of the rig, started with it (its URL with the operator token is
    printed); ``foxglove``: the port of a Foxglove WebSocket bridge of the rig's topics (127.0.0.1).  Both run
    off the loop (nice 10) and end with the rig; neither one's death stops the test.  ``compose``: which
    nodes share a process (:func:`~.topology.rig_processes`).  ``servo``: ``compiled`` runs the composed
    plant's servo ticks in its compiled loop (:mod:`pdtm_ros.ros.compiled`), ``python`` on the nodes' Python
    path."""

    cfg: LabConfig
    out: Path
    ac: str = "realistic"
    clock: str = "sim"
    quiet: bool = False
    timeout: float | None = None
    hosts: tuple[str, ...] = ()
    host_shm: bool = False
    plant: str = "ros"
    link: str | None = None
    pdtc_wait: float = 600.0
    hold_timeout: float | None = None
    site: socket.socket | None = None
    on_ready: Callable[[], None] | None = None
    console: tuple[str, int] | None = None
    foxglove: int | None = None
    compose: str = "plant"
    servo: str = "python"

    def __post_init__(self):
        object.__setattr__(self, "out", Path(self.out))
        object.__setattr__(self, "hosts", tuple(self.hosts or ()))
        rig_processes(self.ac, self.plant, self.compose, self.controller)  # a bad mode says so first
        if os.environ.get(RT_ENV):  # (told first, as the run's other refusals come after it)
            try:
                warning = realtime_warning(realtime_options(os.environ[RT_ENV]), self.cfg, self.clock)
            except ValueError as exc:
                raise ConfigError(str(exc)) from None
            if warning:
                print(f"pdtm rig: warning: {warning}", file=sys.stderr)
        refused = (
            (self.compose == "all" and self.plant == "bridge",
             "--compose all with --plant bridge: not supported; use --compose plant or none (with the bridge "
             "there is no emulated plant to compose: the lab device is its own process)"),
            (self.compose == "all" and self.site is not None,
             "pdtm site --compose all: not supported (the site_server serves its client's socket in a process of "
             "its own); use --compose plant or none"),
            (self.plant == "bridge" and self.ac != "realistic",
             "--plant bridge: needs --ac realistic (the lab device runs the servo-rate plant)"),
            (self.plant != "bridge" and self.link is not None, "--link: only with --plant bridge"),
            (self.out.exists() and any(self.out.iterdir()),
             f"--out {self.out}: exists and is not empty; choose a new directory (runs never overwrite)"),
            (self.host_shm and not self.hosts,
             "--host-shm applies to a multi-host rig only: give the --host placements too"),
            (bool(self.hosts) and self.plant == "bridge",
             "--host with --plant bridge: not supported (the lab device is reached on 127.0.0.1); run the "
             "multi-host rig with the emulated plant nodes"))
        for bad, why in refused:
            if bad:
                raise ConfigError(why)
        if self.servo not in SERVO_PATHS:
            raise ConfigError(f"--servo {self.servo!r}: choose one of {', '.join(SERVO_PATHS)}")
        if self.servo == "compiled":
            plant = next((nodes for _name, nodes in rig_processes(self.ac, self.plant, self.compose, self.controller)
                          if "building" in nodes), ())
            shared = {"clock_mode": self.clock, "ac_mode": self.ac, "fault_plan": self.cfg.shared["fault_plan"]}
            why = unsupported(shared, plant)
            if why:
                raise ConfigError(f"--servo compiled: {why}")

    @property
    def controller(self) -> str:
        """The node in the PDTC's place: pdtc, or site_server (pdtm site)."""
        return "pdtc" if self.site is None else "site_server"


def realtime_warning(rt: dict, cfg: LabConfig, clock: str) -> str | None:
    """What to tell before the start: real-time threads that can starve the rest of a small machine."""
    rate = float(cfg.shared["servo_rate_hz"])
    if clock == "real" and "fifo" in rt and rt.get("all") and rate > 1024 and (os.cpu_count() or 1) <= 2:
        return (f"{RT_ENV}={os.environ[RT_ENV]} at {rate:g} Hz on {os.cpu_count()} CPUs: the AC's and the plant's "
                "real-time threads can leave the PDTC and the recorder no CPU (the AC's watchdogs trip); drop "
                f"',all' from {RT_ENV} to give the loop threads alone real-time priority (the default)")
    return None


def rig_config(spec: RigSpec) -> tuple[LabConfig, socket.socket | None]:
    """The config the rig's nodes get (its params file), and with --plant bridge the lab device's bound socket.
    The launcher's keys: the clock and the AC, a recorder (OUT/bag, the result's topics among those chosen),
    the PDTC's checkpoint (realistic AC; the site's client holds the test's state: none), and the topics
    every writer must wait for the recorder's reader on."""
    cfg = spec.cfg.replace(clock_mode=spec.clock, ac_mode=spec.ac, record=True)
    chosen = cfg.sections["recorder"]["topics"]  # (replace refused one the rig does not carry)
    recorder = {"output": str((spec.out / "bag").resolve())}
    if chosen:  # some topics, and what the rig's result needs
        recorder["topics"] = list(dict.fromkeys([*chosen, *RESULT_TOPICS]))
    pdtc = {"checkpoint": str((spec.out / CHECKPOINT_FILE).resolve())} if spec.ac == "realistic" and \
        spec.site is None else {}
    cfg = cfg.replace(recorder=recorder, pdtc=pdtc)
    sock = None
    if spec.plant == "bridge":
        cfg, sock = bridge_setup(cfg, spec.link)
    # Sim clock: the lockstep runs on the tick stamps of the messages, and the recorder stamps the bag with
    # them (see nodes/recorder.py); no node needs rclpy's own /clock reader.
    return cfg.replace(record_topics=recorded_topics(cfg)), sock


def bridge_setup(cfg: LabConfig, link: str | None) -> tuple[LabConfig, socket.socket]:
    """--plant bridge: bind the lab device's socket on 127.0.0.1 (handed to the device process, so the
    port is known before either end starts), point the bridge at it, and record only the topics that
    exist without the emulated plant."""
    from pdtm_ros.hil.link import listener
    from pdtm_ros.interfaces import rig_topic_specs
    from pdtm_ros.params import assembly

    assembly.refuse_daq_faults(assembly.make_fault_plan(cfg, cfg.n_floors))
    hb = cfg.sections["hardware_bridge"]
    kind = link or hb["link"]
    if hb["drop_every"] and kind != "udp":
        raise ConfigError("hardware_bridge.drop_every: datagram loss is a UDP fault; use --link udp")
    sock = listener(kind, "127.0.0.1", 0)
    topics = [t for t in (cfg.sections["recorder"]["topics"] or list(rig_topic_specs(cfg))) if t not in PLANT_TOPICS]
    return cfg.replace(hardware_bridge={"link": kind, "host": "127.0.0.1", "port": sock.getsockname()[1],
                                        "floors": cfg.n_floors}, recorder={"topics": topics}), sock


def site_listener(port: int) -> socket.socket:
    """pdtm site: the listening TCP socket on 127.0.0.1:``port`` (0: any free one) the site_server will serve."""
    listener = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
    try:
        listener.bind(("127.0.0.1", port))
    except OSError as exc:
        listener.close()
        raise ConfigError(f"--port {port}: cannot listen on 127.0.0.1:{port} ({exc.strerror}); "
                          "choose another port, or 0 for any free one") from None
    listener.listen(1)
    return listener
