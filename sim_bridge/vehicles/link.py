"""One UDP MAVLink 2 endpoint of a software vehicle: framing, peers, loss, bad-input accounting.

A PX4 SITL instance talks UDP: it *sends first* to a configured client port (so a ground
station or MAVSDK listening with ``udpin://`` discovers it) and answers whoever talks to it.
:class:`MavlinkLink` does the same for one vehicle and knows nothing about flying:

* every datagram is split into MAVLink frames by their own length fields and each frame is
  decoded on its own, so a corrupted frame costs that frame only, never the rest of the
  stream; random bytes, bad CRCs, truncated frames and unparseable payloads are counted in
  :attr:`LinkStats.malformed` and otherwise ignored (nothing a peer sends can raise);
* every address that sent at least one valid frame becomes a *peer*; broadcasts (telemetry
  streams) go to the configured client and to all peers, replies go to the requester only,
  so several clients (planner, bridge, a person's MAVSDK script) share one vehicle;
* or, with ``one_client`` (what PX4's UDP links do, ``set_client_source_initialized`` in its
  receiver), the first address that sends a valid frame becomes the link's only partner, for
  good: everything, replies included, goes to it; others are still heard (their commands
  act) but never answered, so a second client on the same port gets nothing back;
* an optional, seeded packet loss (``drop_rate``) applies to both directions, for testing
  that clients and the mission protocol survive a lossy radio.

Each peer gets its own MAVLink encoder, so every link sees a gap-free sequence number
(clients use it to estimate link quality).
"""

from __future__ import annotations

import logging
import random
import socket
import time
from dataclasses import dataclass, field

from sim_bridge.bus.mavlink import mavlink2, setup_signing

Address = tuple[str, int]

_MAGIC_V2 = 0xFD
_MAGIC_V1 = 0xFE
_HEADER_V2 = 10
_HEADER_V1 = 6
log = logging.getLogger(__name__)
_SIGNATURE_LEN = 13
_MAX_DATAGRAMS_PER_POLL = 512  # bounds the work of one poll so a flood cannot starve the flight loop
#: A peer heard within this many seconds is active: a full table never evicts it for a newcomer
#: (clients send a HEARTBEAT every second, so three missed ones make a peer idle).
PEER_ACTIVE_S = 3.0


@dataclass
class LinkStats:
    """Counters of one link; plain ints so tests and operators can read them any time."""

    rx_datagrams: int = 0
    rx_messages: int = 0
    malformed: int = 0  # frames that failed to decode + stretches of bytes that are no frame at all
    unknown_messages: int = 0  # well-formed frames of a message id this dialect does not know
    rx_dropped: int = 0  # simulated loss, inbound
    tx_messages: int = 0
    tx_dropped: int = 0  # simulated loss, outbound
    tx_errors: int = 0  # sendto failures (no route, buffer full): the datagram is lost like on a radio
    unanswered_messages: int = 0  # one_client: heard from an address other than the partner
    refused_unsigned: int = 0  # with a signing key: frames unsigned or wrongly signed, ignored


@dataclass
class Peer:
    address: Address
    encoder: mavlink2.MAVLink
    last_rx: float
    static: bool = False  # the configured client: kept even when silent
    sysid: int = 0  # MAVLink identity seen from this address (last message)
    compid: int = 0


@dataclass
class Received:
    """A decoded message and where it came from (the address to reply to)."""

    msg: mavlink2.MAVLink_message
    address: Address
    sysid: int
    compid: int


def split_frames(data: bytes) -> tuple[list[bytes], int]:
    """Cut a datagram into candidate MAVLink frames; returns (frames, number of junk stretches).

    Linear in the datagram length whatever it contains: a frame whose length field is wrong
    consumes its claimed length (like the C parser), bytes before a start marker are one
    junk stretch, a frame cut short by the end of the datagram is one more.
    """
    frames: list[bytes] = []
    junk = 0
    i, n = 0, len(data)
    while i < n:
        magic = data[i]
        if magic in (_MAGIC_V2, _MAGIC_V1):
            header = _HEADER_V2 if magic == _MAGIC_V2 else _HEADER_V1
            if i + 3 > n:
                junk += 1
                break
            total = header + data[i + 1] + 2
            if magic == _MAGIC_V2 and data[i + 2] & mavlink2.MAVLINK_IFLAG_SIGNED:
                total += _SIGNATURE_LEN
            if i + total > n:
                junk += 1  # truncated
                break
            frames.append(data[i : i + total])
            i += total
        else:
            j1, j2 = data.find(b"\xfd", i), data.find(b"\xfe", i)
            nxt = min((j for j in (j1, j2) if j >= 0), default=n)
            junk += 1
            i = nxt
    return frames, junk


class MavlinkLink:
    """Non-blocking UDP socket plus MAVLink 2 framing for one vehicle (sysid, compid).

    Not thread-safe: the vehicle's worker thread is its only user.
    """

    def __init__(
        self,
        sysid: int,
        compid: int,
        bind: Address,
        client: Address | None,
        *,
        drop_rate: float = 0.0,
        rng: random.Random | None = None,
        max_peers: int = 16,
        peer_timeout_s: float = 10.0,
        clock=time.monotonic,
        one_client: bool = False,
        signing_key: bytes | None = None,
    ) -> None:
        if not 0.0 <= drop_rate < 1.0:
            raise ValueError(f"drop_rate must be in [0, 1), got {drop_rate}")
        self.sysid, self.compid = sysid, compid
        self.drop_rate = drop_rate
        self._rng = rng or random.Random()
        self._clock = clock
        self.max_peers = max_peers
        self.peer_timeout_s = peer_timeout_s
        self.stats = LinkStats()
        self.peers_refused = 0  # newcomers not kept: the table was full of active clients
        self.one_client = one_client
        self.partner: Address | None = None  # one_client: the address the link locked onto
        self.signing_key = signing_key  # MAVLink 2 signing: sign every frame, refuse unsigned ones
        self._decoder = mavlink2.MAVLink(None, srcSystem=sysid, srcComponent=compid)
        self._decoder.robust_parsing = True
        if signing_key is not None:
            setup_signing(self._decoder, signing_key, sign_outgoing=False)
        self._peers: dict[Address, Peer] = {}
        self._sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        try:
            self._sock.setblocking(False)
            self._sock.bind(bind)
        except OSError:
            self._sock.close()
            raise
        self.address: Address = self._sock.getsockname()
        if client is not None:
            self._peers[client] = Peer(client, self._encoder(), self._clock(), static=True)

    # ------------------------------------------------------------------ plumbing
    def _encoder(self) -> mavlink2.MAVLink:
        enc = mavlink2.MAVLink(None, srcSystem=self.sysid, srcComponent=self.compid)
        if self.signing_key is not None:
            setup_signing(enc, self.signing_key, sign_outgoing=True)
        return enc

    def fileno(self) -> int:
        return self._sock.fileno()

    @property
    def peers(self) -> list[Peer]:
        return list(self._peers.values())

    def peer(self, address: Address) -> Peer | None:
        return self._peers.get(address)

    def heard(self, address: Address) -> bool:
        """Did this link receive from ``address`` (so a reply to it belongs here)?"""
        return address in self._peers or address == self.partner

    def close(self) -> None:
        self._sock.close()

    # ------------------------------------------------------------------ receive
    def receive(self) -> list[Received]:
        """Read every pending datagram (up to a bound) and return the messages decoded from them."""
        out: list[Received] = []
        for _ in range(_MAX_DATAGRAMS_PER_POLL):
            try:
                data, addr = self._sock.recvfrom(65535)
            except (BlockingIOError, InterruptedError):
                break
            except OSError:  # e.g. ICMP port-unreachable surfacing as ECONNREFUSED: nothing to read
                continue
            self.stats.rx_datagrams += 1
            if self.drop_rate and self._rng.random() < self.drop_rate:
                self.stats.rx_dropped += 1
                continue
            out.extend(self._decode_datagram(data, addr))
        self._expire_peers()
        return out

    def _decode_datagram(self, data: bytes, addr: Address) -> list[Received]:
        frames, junk = split_frames(data)
        self.stats.malformed += junk
        got: list[Received] = []
        for frame in frames:
            try:
                msg = self._decoder.decode(bytearray(frame))
            except Exception as exc:  # MAVError, struct / value errors from a hostile payload: all just bad input
                if self.signing_key is not None and "signature" in str(exc):
                    self.stats.refused_unsigned += 1  # an unsigned or forged command: not obeyed, not answered
                else:
                    self.stats.malformed += 1
                continue
            if isinstance(msg, mavlink2.MAVLink_bad_data):
                self.stats.malformed += 1
                continue
            if isinstance(msg, mavlink2.MAVLink_unknown):
                self.stats.unknown_messages += 1
                continue
            hdr = msg.get_header()
            got.append(Received(msg, addr, hdr.srcSystem, hdr.srcComponent))
        if got and self.one_client:
            self.stats.rx_messages += len(got)
            if self.partner is None:  # lock on, forgetting the configured client
                self.partner = addr
                self._peers = {addr: Peer(addr, self._encoder(), self._clock(), static=True)}
            elif addr != self.partner:
                self.stats.unanswered_messages += len(got)
        elif got:
            self.stats.rx_messages += len(got)
            peer = self._peers.get(addr)
            if peer is None:
                peer = self._add_peer(addr)
            peer.last_rx = self._clock()
            peer.sysid, peer.compid = got[-1].sysid, got[-1].compid
        return got

    def _add_peer(self, addr: Address) -> Peer:
        """A new client. The table of answered clients is bounded at ``max_peers``; when it is
        full a newcomer takes the place of the least recently heard peer only if that one has been
        idle :data:`PEER_ACTIVE_S`; otherwise the newcomer is not kept (``peers_refused``, one log
        line per link): it gets direct replies to its requests but none of the streams, and the
        clients already there keep theirs. A flood of spoofed source addresses therefore fills at
        most the free places and evicts no active client. (With ``one_client``, strict PX4, the
        first client is the partner for good and the table only decides who gets replies.)"""
        dynamic = [p for p in self._peers.values() if not p.static]
        if len(dynamic) >= self.max_peers:
            oldest = min(dynamic, key=lambda p: p.last_rx)
            if self._clock() - oldest.last_rx <= PEER_ACTIVE_S:
                self.peers_refused += 1
                if self.peers_refused == 1:
                    log.warning("uav %d: port %d serves %d active clients already: %s:%d gets replies only, "
                                "no streams (counted in peers_refused)", self.sysid, self.address[1],
                                self.max_peers, *addr)  # fmt: skip
                return Peer(addr, self._encoder(), self._clock())  # not kept: nothing grows
            del self._peers[oldest.address]
        peer = Peer(addr, self._encoder(), self._clock())
        self._peers[addr] = peer
        return peer

    def _expire_peers(self) -> None:
        now = self._clock()
        for addr in [a for a, p in self._peers.items() if not p.static and now - p.last_rx > self.peer_timeout_s]:
            del self._peers[addr]

    # ------------------------------------------------------------------ send
    def send(self, msg: mavlink2.MAVLink_message, to: Address | None = None, compid: int | None = None) -> None:
        """Send to one address (a reply) or, with ``to=None``, to the client and every peer.

        ``compid`` sends as another component of the same vehicle (its camera, say)."""
        # A one-client link talks to its partner only, replies included.
        broadcast = to is None or self.one_client
        targets = self._peers.values() if broadcast else [self._peers.get(to) or self._add_peer(to)]
        for peer in list(targets):
            enc = peer.encoder
            if compid is not None and compid != self.compid:
                enc.srcComponent = compid
                try:
                    buf = msg.pack(enc, force_mavlink1=False)
                finally:
                    enc.srcComponent = self.compid
            else:
                buf = msg.pack(enc)
            enc.seq = (enc.seq + 1) % 256
            self.stats.tx_messages += 1
            if self.drop_rate and self._rng.random() < self.drop_rate:
                self.stats.tx_dropped += 1
                continue
            try:
                self._sock.sendto(buf, peer.address)
            except OSError:
                self.stats.tx_errors += 1


@dataclass
class Sender:
    """Who sent a request: where to reply and whom to address (target_system / target_component)."""

    address: Address
    sysid: int
    compid: int
    key: tuple = field(init=False)

    def __post_init__(self) -> None:
        self.key = (self.address, self.sysid, self.compid)
