"""Who may subscribe to a publisher: CURVE keys from an allow directory, and/or IP addresses.

A ``ServerSecurity`` is made from the options (key files read and checked there, before any
socket), then ``attach(context, socket)`` turns the publisher's socket into a CURVE server (with
keys) and starts two small threads beside it, never on the sending path:

- the ZAP handler (``zmq.auth``'s checks, served by a thread of ours, see ``_Authenticator``;
  subclassed to see each verdict): a client
  whose public key is not in the allow directory, or whose address is not in ``allow``, is
  refused; libzmq then sends it nothing;
- a watcher on the socket's monitor (handshakes that fail before ZAP is asked: a plain client
  at a CURVE server, a client holding the wrong server key) that also rescans the allow
  directory every ``RELOAD_INTERVAL_S`` and swaps the key set in when a ``*.key`` file was added,
  removed or rewritten: no restart.

Every refused handshake is counted by reason (``REASONS``) and logged once per key (or address,
or reason when the handshake names neither: the monitor gives the bound endpoint, not the
peer's). ``refused`` counts handshake attempts, not clients: libzmq retries a client holding
the wrong server key by itself about every 100-150 ms, for ever, each attempt refused and
counted (a client without keys: once or a few times, then not); libzmq never retries a ZAP
refusal (unlisted key, address): our subscribers connect again themselves, backing off
(``subscriber.REFUSED_RETRY_S``), so a client gets in once its key is listed.

A key file in the allow directory that does not parse is skipped, counted (``bad_key_files``)
and logged once per file; nothing in the directory stops the watcher.
"""

from __future__ import annotations

import asyncio
import contextlib
import errno
import ipaddress
import logging
import threading
import time
from collections.abc import Iterable
from typing import Any

import zmq
from zmq.auth.base import Authenticator
from zmq.utils.monitor import parse_monitor_message

from .keys import PathLike, dir_signature, load_secret, scan_allow_dir

log = logging.getLogger(__name__)

#: ZAP domain of a mocapstream publisher (libzmq asks ZAP about NULL clients only with one).
DOMAIN = "mocapstream"
#: How often the allow directory is looked at for added, removed or changed keys.
RELOAD_INTERVAL_S = 0.5
#: How long a second thread's count waits for the first one's log line (a stuck log sink
#: delays a count at most this long, never for good).
SAY_WAIT_S = 5.0
#: How long the ZAP thread waits for a request before it looks for a stop again.
ZAP_POLL_MS = 200
_ZAP_ENDPOINT = "inproc://zeromq.zap.01"
_EVENTS = (
    zmq.EVENT_HANDSHAKE_SUCCEEDED
    | zmq.EVENT_HANDSHAKE_FAILED_NO_DETAIL
    | zmq.EVENT_HANDSHAKE_FAILED_PROTOCOL
    | zmq.EVENT_HANDSHAKE_FAILED_AUTH
)
#: Why a handshake was refused: a key not in the allow directory (ZAP); an address not in
#: ``allow`` (ZAP); a client without CURVE keys at a CURVE server; anything else (another
#: server key: the client's HELLO does not decrypt). libzmq reports a plain client either as a
#: mechanism mismatch or, when the client saw the mismatch first and hung up, as NO_DETAIL with
#: EPIPE/ECONNRESET: both are ``no-key`` (a client with the wrong server key does not hang up
#: first: the server is the one to find its HELLO undecryptable).
REASONS = ("unlisted-key", "address", "no-key", "bad-handshake", "check-failed",
           "zap-stopped")
_HUNG_UP_ERRNOS = (errno.EPIPE, errno.ECONNRESET)


def normal_address(text: str) -> str:
    """An address as it is compared: ``::ffff:10.0.0.5`` (an IPv4 client of a dual-stack
    ``tcp://[::]:port`` socket) is ``10.0.0.5``; other text is kept as it is."""
    try:
        ip = ipaddress.ip_address(text.strip("[]"))
    except ValueError:
        return text
    mapped = getattr(ip, "ipv4_mapped", None)
    return str(mapped if mapped is not None else ip)


def parse_addresses(addresses: Iterable[str]) -> list[str]:
    """IP addresses as ZAP spells them (``ValueError`` for a host name: ZAP sees addresses)."""
    out = []
    for a in addresses:
        text = a.strip()
        if not text:
            continue
        try:
            ipaddress.ip_address(text.strip("[]"))
        except ValueError:
            raise ValueError(
                f"allow: {text!r} is not an IP address (ZeroMQ's ZAP sees the peer's address, "
                "not its name)"
            ) from None
        out.append(normal_address(text))
    if not out:
        raise ValueError("allow: no address given")
    return out


class _Authenticator(Authenticator):
    """``zmq.auth``'s handler, telling ``ServerSecurity`` each refusal with its client, served
    by a thread of ours. Not ``zmq.auth.ThreadAuthenticator``: its thread waits in an asyncio
    poller on ZeroMQ's edge-triggered descriptors, and in one full test run of about 50 here it
    missed its wake-up for good, answering neither clients nor its TERMINATE (so closing the
    context hung). This thread polls the ZAP socket itself (level-triggered ``zmq_poll``) with
    a timeout, so it always sees a request and a stop."""

    def __init__(self, owner: ServerSecurity, context: zmq.Context) -> None:
        super().__init__(context, log=logging.getLogger(__name__ + ".zap"))
        self._owner = owner
        self._request: tuple[str, bytes, bytes | None] = ("", b"", None)
        self._stopping = threading.Event()
        self.thread: threading.Thread | None = None

    def start(self) -> None:
        super().start()  # binds the ZAP socket here; from now on only the thread touches it
        self.thread = threading.Thread(target=self._serve, name="mocapstream-zmq-zap",
                                       daemon=True)
        self.thread.start()

    def stop_serving(self, timeout: float = 5.0) -> None:
        """End the thread (it closes the ZAP socket) within about ``ZAP_POLL_MS``."""
        self._stopping.set()
        if self.thread is not None:
            self.thread.join(timeout)

    def _serve(self) -> None:
        loop = asyncio.new_event_loop()  # zmq.auth's handler is a coroutine; it awaits nothing
        sock = self.zap_socket
        try:
            while not self._stopping.is_set():
                try:
                    if not sock.poll(ZAP_POLL_MS):
                        continue
                    msg = sock.recv_multipart()
                except zmq.ContextTerminated:
                    return
                self._request = ("", b"", None)  # a request's own, never the one before
                try:
                    loop.run_until_complete(self.handle_zap_message(msg))
                except Exception as exc:  # answer anyway: a REP socket must reply to go on
                    self._owner._watch_error(exc)
                    with contextlib.suppress(zmq.ZMQError):
                        super()._send_zap_reply(msg[1] if len(msg) >= 2 else b"", b"500",
                                                b"internal error")
                    address = self._request[0] or "?"
                    with contextlib.suppress(Exception):
                        self._owner._refuse("check-failed", address, f"a subscriber from "
                                            f"{address}: checking it failed ({exc})")
        finally:
            loop.close()
            sock.close(0)
            self.zap_socket = None  # type: ignore[assignment]

    async def handle_zap_message(self, msg: list[bytes]) -> None:
        if len(msg) < 2:  # zmq.auth leaves it unanswered, and a REP socket then takes no more
            super()._send_zap_reply(b"", b"400", b"Not enough frames")
            return
        if len(msg) >= 6:
            address = normal_address(msg[3].decode("utf-8", "replace"))
            msg = [*msg[:3], address.encode(), *msg[4:]]  # what the allow list is matched with
            key = msg[6] if msg[5] == b"CURVE" and len(msg) == 7 else None
            self._request = (address, msg[5], key)
        await super().handle_zap_message(msg)

    def _send_zap_reply(self, request_id: bytes, status_code: bytes, status_text: bytes,
                        user_id: str = "anonymous") -> None:
        super()._send_zap_reply(request_id, status_code, status_text, user_id)
        if status_code != b"200":
            try:  # the handler's thread must outlive any surprise in our accounting
                self._owner._zap_refused(*self._request, status_text)
            except Exception as exc:
                self._owner._watch_error(exc)


class ServerSecurity:
    """The publisher's guard: ``curve_secret`` + ``curve_allow`` (CURVE server accepting the
    public keys in that directory) and/or ``allow`` (IP addresses; works without keys)."""

    def __init__(
        self,
        *,
        curve_secret: PathLike | None = None,
        curve_allow: PathLike | None = None,
        allow: Iterable[str] | None = None,
    ) -> None:
        if (curve_secret is None) != (curve_allow is None):
            raise ValueError("curve_secret and curve_allow go together (the server's secret key "
                             "file and the directory of the public keys it accepts)")
        if curve_secret is None and allow is None:
            raise ValueError("nothing to enforce: give curve_secret + curve_allow, or allow")
        self._cond = threading.Condition()
        self._said: dict[tuple, threading.Event] = {}  # set once its line is logged
        self.bad_key_files = 0
        self.watch_errors = 0
        #: The ZAP handler's thread ended while the publisher runs (said once, in the stats).
        self.zap_stopped = False
        self.allow = None if allow is None else parse_addresses(allow)
        self.curve_allow = None if curve_allow is None else str(curve_allow)
        self._public = self._secret = b""
        self._keys: dict[bytes, bool] = {}
        self._signature: tuple = ()
        if curve_secret is not None:
            self._public, self._secret = load_secret(curve_secret)
            self._signature = dir_signature(self.curve_allow)  # before the scan: never misses
            self._keys, bad = scan_allow_dir(self.curve_allow)  # type: ignore[arg-type]
            self._log_bad(bad)
        self.refused: dict[str, int] = dict.fromkeys(REASONS, 0)
        self.accepted = 0
        self.key_reloads = 0
        self._seen: set[tuple[str, str]] = set()
        self._auth: _Authenticator | None = None
        self._lingering: list[threading.Thread] = []  # stopped, yet still running
        self._watcher: threading.Thread | None = None
        self._stop: zmq.Socket | None = None

    @property
    def curve(self) -> bool:
        return bool(self._secret)

    @property
    def public_key(self) -> bytes:
        """The server's Z85 public key (what clients pass as the server key)."""
        return self._public

    def _say_once(self, key: tuple, say: Any) -> None:
        """``say()`` the first time ``key`` comes, outside the lock (a slow log sink holds up
        no ``stats()`` or ``wait()``); a later caller, on any thread, returns once that line
        is written, so no count moves before the line that goes with it."""
        with self._cond:
            said = self._said.get(key)
            first = said is None
            if said is None:
                said = self._said[key] = threading.Event()
        if first:
            try:
                say()
            finally:
                said.set()
        else:
            said.wait(SAY_WAIT_S)

    def _log_bad(self, bad: list[str]) -> None:
        for message in bad:
            self._say_once(("bad", message),
                           lambda m=message: log.warning("allow directory: skipped %s", m))
        with self._cond:  # after the lines: whoever waits on the count finds them logged
            self.bad_key_files = len(bad)
            self._cond.notify_all()

    # --- wiring ------------------------------------------------------------------------------

    def attach(self, context: zmq.Context, sock: zmq.Socket) -> None:
        """Set ``sock`` up (before it binds) and start the ZAP handler and the watcher."""
        auth = _Authenticator(self, context)
        try:
            auth.start()
        except zmq.ZMQError as exc:
            if auth.zap_socket is not None:
                auth.zap_socket.close(0)
            auth.zap_socket = None  # type: ignore[assignment]
            raise ValueError(
                f"this ZeroMQ context already has a ZAP handler ({exc}): give each secured "
                "publisher its own context (the default)"
            ) from None
        self._auth = auth
        if self.allow is not None:
            auth.allow(*self.allow)
        if self.curve:
            auth.certs[DOMAIN] = self._keys
            sock.curve_server = True
            sock.curve_secretkey = self._secret
            sock.curve_publickey = self._public
        sock.zap_domain = DOMAIN.encode()
        # without it libzmq lets every handshake through once no ZAP handler answers (a handler
        # that ended would open the door); with it such a handshake fails
        enforce = getattr(zmq, "ZAP_ENFORCE_DOMAIN", None)
        try:
            if enforce is None:
                raise zmq.ZMQError(errno.EINVAL)
            sock.setsockopt(enforce, 1)
        except zmq.ZMQError:
            self.stop_zap()
            raise ValueError(f"this libzmq ({zmq.zmq_version()}) cannot enforce the ZAP "
                             "domain (ZMQ_ZAP_ENFORCE_DOMAIN, libzmq >= 4.3): a secured "
                             "publisher would let everyone in if its ZAP handler stopped"
                             ) from None
        monitor = sock.get_monitor_socket(_EVENTS)
        endpoint = f"inproc://mocapstream.security.{id(self)}"
        self._stop = context.socket(zmq.PAIR)
        self._stop.bind(endpoint)
        wake = context.socket(zmq.PAIR)
        wake.connect(endpoint)
        self._watcher = threading.Thread(
            target=self._watch, args=(monitor, wake), name="mocapstream-zmq-security", daemon=True
        )
        self._watcher.start()

    def stop_watching(self, sock: zmq.Socket) -> None:
        """Stop the monitor and the watcher (before the publisher closes its socket). The
        monitor goes first, while the watcher still reads its socket: libzmq's last event
        (MONITOR_STOPPED) would block a socket nobody reads."""
        try:
            sock.disable_monitor()
        except zmq.ZMQError:
            pass
        if self._watcher is not None and self._stop is not None:
            if self._watcher.is_alive():
                try:  # never blocks: a watcher that is gone has no peer socket to take it
                    self._stop.send(b"stop", zmq.NOBLOCK)
                except zmq.ZMQError:
                    pass
                self._watcher.join(5.0)
            self._stop.close(0)
            if self._watcher.is_alive():
                self._lingering.append(self._watcher)
            self._watcher = None

    def stop_zap(self) -> None:
        """Stop the ZAP handler (after the publisher closed its socket); its thread sees the
        stop within ``ZAP_POLL_MS`` and closes the ZAP socket itself."""
        auth, self._auth = self._auth, None
        if auth is not None:
            auth.stop_serving()
            if auth.thread is not None and auth.thread.is_alive():
                self._lingering.append(auth.thread)

    def threads_alive(self) -> bool:
        """Whether a security thread outlived its stop (``ctx.term()`` would wait on it)."""
        return any(t.is_alive() for t in self._lingering)

    def zap_alive(self) -> bool:
        """Whether the ZAP handler still answers (without it no new subscriber gets in)."""
        auth = self._auth
        return auth is not None and auth.thread is not None and auth.thread.is_alive()

    def _check_zap(self) -> None:
        if self._auth is not None and not self.zap_alive() and not self.zap_stopped:
            log.error("ZeroMQ publisher's ZAP handler stopped: no new subscriber can get in "
                      "(those connected keep receiving); restart the publisher")
            with self._cond:  # only the watcher thread gets here: said once
                self.zap_stopped = True
                self._cond.notify_all()

    def _watch_error(self, exc: BaseException) -> None:
        """A bug or a surprise in a security thread: counted, logged once per kind."""
        kind = type(exc).__name__
        try:
            self._say_once(("error", kind), lambda: log.error(
                "ZeroMQ publisher's security threads: %s: %s; going on (further errors of this "
                "kind are counted)", kind, exc, exc_info=exc))
        finally:
            with self._cond:  # wait() is woken by every change it may be waiting for
                self.watch_errors += 1
                self._cond.notify_all()

    def _watch(self, monitor: zmq.Socket, wake: zmq.Socket) -> None:
        poller = zmq.Poller()
        poller.register(monitor, zmq.POLLIN)
        poller.register(wake, zmq.POLLIN)
        next_scan = time.monotonic() + RELOAD_INTERVAL_S
        try:
            while True:
                try:
                    ms = int(max(0.0, next_scan - time.monotonic()) * 1000) + 1
                    events = dict(poller.poll(ms))
                    if wake in events:
                        return
                    if monitor in events:
                        while True:
                            try:
                                event = parse_monitor_message(monitor.recv_multipart(zmq.NOBLOCK))
                            except zmq.Again:
                                break
                            self._monitor_event(event["event"], event["value"])
                    if time.monotonic() >= next_scan:
                        next_scan = time.monotonic() + RELOAD_INTERVAL_S
                        self._check_zap()
                        if self.curve:
                            self._rescan()
                except zmq.ContextTerminated:
                    return
                except Exception as exc:  # a bug or a surprise: log it, count it, carry on
                    self._watch_error(exc)
                    try:
                        if wake.poll(int(RELOAD_INTERVAL_S * 1000)):  # no busy loop on a repeat
                            return
                    except zmq.ZMQError:  # the context is going away
                        return
        finally:
            monitor.close(0)
            wake.close(0)

    # --- verdicts ------------------------------------------------------------------------------

    def _monitor_event(self, event: int, value: int) -> None:
        if event == zmq.EVENT_HANDSHAKE_SUCCEEDED:
            with self._cond:
                self.accepted += 1
                self._cond.notify_all()
        elif event == zmq.EVENT_HANDSHAKE_FAILED_AUTH:
            return  # a ZAP refusal: counted with its key or address by the handler
        elif event not in (zmq.EVENT_HANDSHAKE_FAILED_PROTOCOL,
                           zmq.EVENT_HANDSHAKE_FAILED_NO_DETAIL):
            return  # MONITOR_STOPPED at the end
        elif self._auth is not None and not self.zap_alive():
            self._refuse("zap-stopped", "", "a subscriber: the ZAP handler has stopped, so no "
                         "one gets in (restart the publisher)")
        elif value == zmq.PROTOCOL_ERROR_ZMTP_MECHANISM_MISMATCH or (
            event == zmq.EVENT_HANDSHAKE_FAILED_NO_DETAIL and value in _HUNG_UP_ERRNOS
        ):  # the two ways libzmq reports one plain client (see REASONS)
            if self.curve:
                self._refuse("no-key", "", "a subscriber without CURVE keys (a plain connection)")
            else:
                self._refuse("bad-handshake", "", "a subscriber that speaks CURVE (this "
                             "publisher has no keys: give it a curve_secret, or the subscriber "
                             "none)")
        else:
            self._refuse("bad-handshake", "",
                         "a subscriber whose CURVE handshake failed (it holds another server "
                         "key: libzmq retries it about every 100 ms, each attempt counted)")

    def _zap_refused(self, address: str, mechanism: bytes, key: bytes | None,
                     text: bytes) -> None:
        if self.allow is not None and address not in self.allow:
            self._refuse("address", address, f"a subscriber from {address}, not in the allowed "
                         f"addresses ({', '.join(self.allow)})")
        elif mechanism == b"CURVE" and key is not None:
            from zmq.utils import z85

            z = z85.encode(key).decode()
            self._refuse("unlisted-key", z, f"a subscriber from {address} with CURVE key {z}, "
                         f"not in {self.curve_allow} (add its .key file there to let it in)")
        else:
            self._refuse("bad-handshake", address,
                         f"a subscriber from {address} ({text.decode('utf-8', 'replace')})")

    def _refuse(self, reason: str, who: str, what: str) -> None:
        try:
            self._say_once(("refused", reason, who), lambda: log.warning(
                "ZeroMQ publisher refused %s; further refusals of it are counted", what))
        finally:  # counted even if a log handler raised
            with self._cond:  # after the line: whoever waits on the count finds it said
                self._seen.add((reason, who))
                self.refused[reason] += 1
                self._cond.notify_all()

    def _rescan(self) -> None:
        assert self.curve_allow is not None
        signature = dir_signature(self.curve_allow)
        if signature == self._signature:
            return
        try:
            keys, bad = scan_allow_dir(self.curve_allow)
        except ValueError as exc:  # the directory was removed: keep the keys it had
            self._signature = signature
            log.warning("allow directory: %s; keeping the %d keys read before", exc,
                        len(self._keys))
            return
        self._signature = signature  # after the scan: one that failed is tried again
        self._log_bad(bad)
        if self._auth is not None:
            self._auth.certs[DOMAIN] = keys  # one assignment: the handler sees old or new
        log.info("allow directory %s reloaded: %d keys", self.curve_allow, len(keys))
        with self._cond:
            self._keys = keys
            self.key_reloads += 1
            self._cond.notify_all()

    # --- what it did -------------------------------------------------------------------------

    def wait(self, predicate: Any, timeout: float) -> bool:
        """Block until ``predicate(self.stats())`` holds (True) or ``timeout`` s pass (False)."""
        with self._cond:
            return self._cond.wait_for(lambda: predicate(self._stats()), timeout)

    def _stats(self) -> dict:
        out: dict[str, Any] = {
            "security": "curve" if self.curve else "addresses",
            "refused": sum(self.refused.values()),
            "refused_by_reason": {k: v for k, v in self.refused.items() if v},
            "refused_distinct": len(self._seen),
            "accepted": self.accepted,
        }
        if self.curve:
            out["allowed_keys"] = len(self._keys)
            out["key_reloads"] = self.key_reloads
            out["bad_key_files"] = self.bad_key_files
        if self.watch_errors:
            out["watch_errors"] = self.watch_errors
        if self.zap_stopped:
            out["zap_stopped"] = True
        if self.allow is not None:
            out["allowed_addresses"] = list(self.allow)
        return out

    def stats(self) -> dict:
        with self._cond:
            return self._stats()


def apply_client(sock: zmq.Socket, curve_secret: PathLike | None,
                 curve_server_key: PathLike | None) -> bool:
    """Make ``sock`` (before it connects) a CURVE client with the keys of these files; False
    (nothing set) when neither is given."""
    if curve_secret is None and curve_server_key is None:
        return False
    if curve_secret is None or curve_server_key is None:
        raise ValueError("curve_secret and curve_server_key go together (this client's secret "
                         "key file and the server's public key file)")
    from .keys import load_public

    public, secret = load_secret(curve_secret)
    server = load_public(curve_server_key)
    sock.curve_secretkey = secret
    sock.curve_publickey = public
    sock.curve_serverkey = server
    return True


__all__ = [
    "DOMAIN",
    "REASONS",
    "RELOAD_INTERVAL_S",
    "ServerSecurity",
    "apply_client",
    "normal_address",
    "parse_addresses",
]
