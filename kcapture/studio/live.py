"""`kcapture run --studio`: start every agent's body stream towards the collector, stop it on exit.

The rig's address allowlist comes from the agents' addresses; the collector gets the studio's
datagram key (only tagged datagrams count) and the map of each agent's (IP, UDP source port) to its
sensor id (a datagram from there with another id is refused). A rig sensor with a `serial` (written
by calibrate-extrinsics from the capture's `device.yaml`) must be the device its agent reports.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass, field

from kcapture.errors import KcaptureError, quote
from kcapture.formats.protocol import datagram_key
from kcapture.formats.rig import Rig
from kcapture.studio.client import StudioClients
from kcapture.studio.config import Studio, read_studio
from kcapture.studio.control import read_token

log = logging.getLogger(__name__)


def studio_rig(studio: Studio, rig: Rig) -> Rig:
    """`rig` with each sensor's allowlist set to its agent's IP; KcaptureError when a rig sensor has
    no agent, or its agent claims another sensor id."""
    for name, s in rig.sensors.items():
        try:
            agent = studio.agent(name)
        except KeyError:
            raise KcaptureError(f"rig sensor {name} has no agent in {studio.path}") from None
        if agent.sensor_id != s.sensor_id:
            raise KcaptureError(
                f"agent {name} has sensor id {agent.sensor_id} in {studio.path}, the rig says {s.sensor_id}"
            )
        rig = rig.replace_sensor(name, address=(agent.address[0],))
    return rig


def check_serials(rig: Rig, hellos: dict[str, dict]) -> None:
    """KcaptureError naming the sensor, both serials and the remedy when an agent's hello reports
    another device serial than the one `rig` recorded at calibration time (a sensor without one is
    not checked)."""
    for name, hello in hellos.items():
        recorded = rig.sensors[name].serial if name in rig.sensors else None
        reported = str(hello.get("serial"))
        if recorded is not None and reported != recorded:
            raise KcaptureError(
                f"agent {name} reports device serial {quote(reported, 40)}, the rig was calibrated with "
                f"{quote(recorded, 40)} for sensor {name}: recalibrate it (capture, calibrate-extrinsics) "
                f"or remove sensors.{name}.serial from the rig to accept this device"
            )


@dataclass
class StudioLink:
    """Connected agents streaming to the collector; `collector_options` for `Collector(...)`."""

    studio: Studio
    clients: StudioClients
    rig: Rig
    key: bytes
    agents: dict[tuple[str, int], int] = field(default_factory=dict)

    @classmethod
    def connect(cls, path, rig: Rig) -> StudioLink:
        studio = read_studio(path)
        rig = studio_rig(studio, rig)
        token = read_token(studio.token_file)
        clients = StudioClients(studio, token)
        try:
            check_serials(rig, clients.connect(clients=[c for c in clients.clients if c.name in rig.sensors]))
        except BaseException:
            clients.close()
            raise
        return cls(studio, clients, rig, datagram_key(token))

    @property
    def connected(self):
        return [c for c in self.clients.clients if c.name in self.rig.sensors]

    @property
    def collector_options(self) -> dict:
        return {"auth_key": self.key, "agents": self.agents}

    def start(self, address: tuple[str, int]) -> None:
        """Ask every agent to stream body datagrams (tagged) to `address` (IP, port)."""
        host, port = address
        replies = self.clients.each(
            lambda c: c.request("stream_start", {"host": host, "port": port, "tag": True}), self.connected
        )
        for c in self.connected:
            self.agents[(c.entry.address[0], int(replies[c.name].result["source_port"]))] = c.entry.sensor_id
            log.info("%s: streaming to %s:%d", c.name, host, port)

    def close(self) -> None:
        try:
            self.clients.each(lambda c: c.request("stream_stop", timeout_s=5.0), self.connected)
        except KcaptureError as e:
            log.warning("studio: %s", e)
        finally:
            self.clients.close()
