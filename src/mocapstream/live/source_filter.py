"""Which senders a UDP receiver takes datagrams from (``--allow-from``, ``Receiver(sources=)``).

Axis Studio's broadcast has no authentication: anyone who can reach the port can inject
frames. On a shared lab network the receiver can at least drop datagrams whose source address
is not the suit PC's. This is a filter on the claimed source address, not security against a
sender who forges it (UDP source addresses are not verified); the host firewall does the same
job earlier, and ZeroMQ with CURVE is what crosses untrusted networks (docs/FANOUT.md).

Entries are IP addresses (``10.0.0.5``, ``fe80::1``), networks (``10.0.0.0/24``, ``fd00::/64``)
or host names, resolved once, when the filter is made, to every address they have. An IPv4
sender seen by a dual-stack ``[::]`` socket (``::ffff:10.0.0.5``) matches its IPv4 entry; an
IPv6 scope (``%eth0``) is not compared. IPv4 senders match IPv4 entries only: ``::/0`` is
every IPv6 sender, ``0.0.0.0/0`` every IPv4 one.
"""

from __future__ import annotations

import ipaddress
import socket
from collections.abc import Iterable

IPNetwork = ipaddress.IPv4Network | ipaddress.IPv6Network

#: Verdicts kept per source address (a sender spraying forged addresses cannot grow it more).
CACHE_LIMIT = 4096
#: Refused source addresses counted by name in the stats; the rest are counted together.
NAMED_LIMIT = 32


def _normal(text: str) -> ipaddress.IPv4Address | ipaddress.IPv6Address | None:
    try:
        ip = ipaddress.ip_address(text.split("%", 1)[0])
    except ValueError:
        return None
    mapped = getattr(ip, "ipv4_mapped", None)
    return mapped if mapped is not None else ip


def _mapped_base(text: str) -> ipaddress.IPv4Address | None:
    """The IPv4 address of an IPv4-mapped network's base as written (``strict=False`` would
    mask ``::ffff:10.0.0.0/8`` down to ``::/8`` and lose that it was one)."""
    try:
        ip = ipaddress.ip_address(text)
    except ValueError:
        return None
    return getattr(ip, "ipv4_mapped", None)


def parse_entries(entries: Iterable[str]) -> tuple[list[IPNetwork], list[str]]:
    """The networks the entries name (an address is a /32 or /128), and the entries as given.

    ``ValueError`` names an entry that is neither an address, a network nor a name that
    resolves.
    """
    networks: list[IPNetwork] = []
    given: list[str] = []
    if isinstance(entries, str):  # one "10.0.0.5,10.0.0.6" string, not its characters
        entries = [entries]
    for raw in entries:
        for text in str(raw).split(","):
            text = text.strip()
            if not text:
                continue
            given.append(text)
            if "/" in text:
                try:
                    net = ipaddress.ip_network(text.strip("[]"), strict=False)
                except ValueError as exc:
                    raise ValueError(f"allow-from: {text!r} is not a network ({exc})") from None
                mapped = _mapped_base(text.strip("[]").split("/", 1)[0])
                if mapped is not None:  # ::ffff:10.0.0.0/120 is 10.0.0.0/24
                    if net.prefixlen < 96:
                        raise ValueError(f"allow-from: {text!r} reaches beyond the IPv4-mapped "
                                         "addresses (::ffff:0:0/96): give an IPv4 network")
                    net = ipaddress.ip_network(f"{mapped}/{net.prefixlen - 96}", strict=False)
                networks.append(net)
                continue
            ip = _normal(text.strip("[]"))
            if ip is not None:
                networks.append(ipaddress.ip_network(ip))
                continue
            try:
                infos = socket.getaddrinfo(text, None, 0, socket.SOCK_DGRAM)
            except (socket.gaierror, UnicodeError) as exc:
                raise ValueError(
                    f"allow-from: {text!r} is not an IP address or network, and does not "
                    f"resolve as a host name ({exc})"
                ) from None
            for info in infos:
                resolved = _normal(str(info[4][0]))
                if resolved is not None:
                    networks.append(ipaddress.ip_network(resolved))
    if not given:
        raise ValueError("allow-from: no sender given")
    return list(dict.fromkeys(networks)), given


class SourceFilter:
    """``allows(address)`` for each datagram's source address, with what it refused.

    Pure bookkeeping over strings: the transport asks and counts; the verdict of each address
    is kept (up to ``CACHE_LIMIT`` addresses), so the per-datagram cost is one dict lookup.
    """

    def __init__(self, entries: Iterable[str]) -> None:
        self.networks, self.entries = parse_entries(entries)
        self._verdicts: dict[str, bool] = {}
        self._names: dict[str, str] = {}  # a refused address as counted and said
        #: refused datagrams by source address (the first ``NAMED_LIMIT`` addresses)
        self.refused_from: dict[str, int] = {}
        #: refused datagrams from further addresses
        self.refused_other = 0

    @classmethod
    def of(cls, sources: SourceFilter | Iterable[str] | None) -> SourceFilter | None:
        """``sources`` as a filter: None stays None, a filter stays itself."""
        return sources if sources is None or isinstance(sources, cls) else cls(sources)

    def allows(self, address: str) -> bool:
        verdict = self._verdicts.get(address)
        if verdict is None:
            ip = _normal(address)
            verdict = ip is not None and any(ip in net for net in self.networks)
            if len(self._verdicts) < CACHE_LIMIT:
                self._verdicts[address] = verdict
        return verdict

    def refused(self, address: str) -> str | None:
        """Count a refused datagram; the sender's address (IPv4-mapped ones as IPv4) the first
        time it is refused (to say it), else None."""
        text = self._names.get(address)
        if text is None:
            text = str(_normal(address) or address)
            if len(self._names) < CACHE_LIMIT:
                self._names[address] = text
        n = self.refused_from.get(text)
        if n is not None:
            self.refused_from[text] = n + 1
            return None
        if len(self.refused_from) < NAMED_LIMIT:
            self.refused_from[text] = 1
            return text
        self.refused_other += 1
        return text if self.refused_other == 1 else None

    def describe(self) -> str:
        """The entries as given, and what they match where that differs (a resolved name)."""
        given = ", ".join(self.entries)
        nets = ", ".join(_show(n) for n in self.networks)
        return given if nets == given else f"{given} ({nets})"

    def stats(self) -> dict:
        return {
            "allow_from": [_show(n) for n in self.networks],
            "filtered_from": dict(self.refused_from),
            **({"filtered_other": self.refused_other} if self.refused_other else {}),
        }


def _show(net: IPNetwork) -> str:
    """``10.0.0.5`` for a single address, ``10.0.0.0/24`` for a network."""
    if net.prefixlen == net.max_prefixlen:
        return str(net.network_address)
    return str(net)


__all__ = ["CACHE_LIMIT", "NAMED_LIMIT", "SourceFilter", "parse_entries"]
