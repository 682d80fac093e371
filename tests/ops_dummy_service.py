"""A tiny Service for the ops tests: echoes Ack messages from <prefix>/test/in to <prefix>/test/out.

Run as ``python tests/ops_dummy_service.py --connect EP | --listen EP [--name NAME] [--instance I]``.
It does not depend on any real weaksight service, so the launcher/status tests stay independent of them.
"""

from __future__ import annotations

import argparse
import logging

from common.bus import BusConfig, Delivery, ZenohBus
from common.config import ServiceConfig
from common.messages import Ack
from common.service import Service


class EchoService(Service):
    name = "dummy"

    def setup(self) -> None:
        self.inbox = self.input(f"{self.keys.prefix}/test/in", Ack, Delivery.RELIABLE)
        self.out = self.output(f"{self.keys.prefix}/test/out", Ack)

    def loop(self) -> None:
        for msg in self.receive(self.inbox):
            with self.handling(msg):
                if not msg.ok:
                    raise ValueError(f"refusing a not-ok message: {msg.detail}")
                self.out.put(Ack(ok=True, detail=f"echo {msg.detail}"))


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--connect", action="append", default=[])
    ap.add_argument("--listen", action="append", default=[])
    ap.add_argument("--name", default="dummy")
    ap.add_argument("--instance", default="")
    ap.add_argument("--prefix", default="weaksight")
    a = ap.parse_args()
    logging.basicConfig(level=logging.INFO)
    bus_cfg = BusConfig(connect=a.connect, listen=a.listen, multicast_scouting=False, prefix=a.prefix)
    EchoService.name = a.name
    bus = ZenohBus(bus_cfg)
    try:
        EchoService(bus, ServiceConfig(instance=a.instance, bus=bus_cfg)).run()
    finally:
        bus.close()


if __name__ == "__main__":
    main()
