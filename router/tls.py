"""TLS for every link to central (PROTOCOL.md §14 item 8): the ``[tls]`` table of tca.toml.

Without TLS the links are plain TCP, and anyone on the path can read every message,
registration and session token. With a ``[tls]`` table central listens on a ``tls/``
endpoint only, with the certificate and key given there; modules connect to
``tls/<host>:<port>`` and check central's certificate against the CA
(``$TCA_TLS_CA`` or ``Module(tls_ca=)``). The certificate must name the host modules
connect to (subjectAltName DNS or IP)::

    [tls]
    certificate = "certs/central.pem"   # central's certificate chain (PEM)
    private_key = "certs/central.key"   # its private key (PEM); readable by central only
    root_ca = "certs/ca.pem"            # the CA that signed it (modules get this file)

Paths are relative to the toml's folder. Central checks at load time that each file is
there and readable, that the key belongs to the certificate and that the certificate
chains to ``root_ca``, so a wrong file is a clear error at start, not a handshake
failure in every module later.
"""
from __future__ import annotations

import json
import os
import ssl
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from .access import ConfigError, read_config

__all__ = ["TlsConfig", "check_listen", "TLS_KEYS"]

TLS_KEYS = ("certificate", "private_key", "root_ca")

_WHAT = {"certificate": "central's certificate (PEM)", "private_key": "central's private key (PEM)",
         "root_ca": "the CA certificate that signed central's certificate (PEM)"}


@dataclass(frozen=True)
class TlsConfig:
    """Central's TLS files, absolute paths."""

    certificate: Path
    private_key: Path
    root_ca: Path
    source: str = ""

    # -- loading ----------------------------------------------------------------------
    @classmethod
    def load(cls, path: str | os.PathLike) -> "TlsConfig | None":
        """The ``[tls]`` table of a tca.toml; None when it has none. :class:`ConfigError`
        naming the file, the key and what to do when something is wrong."""
        p = Path(path)
        return cls.from_dict(read_config(p), p.resolve().parent, source=str(p))

    @classmethod
    def from_dict(cls, doc: dict[str, Any], base_dir: str | os.PathLike,
                  source: str = "<dict>") -> "TlsConfig | None":
        """From a parsed tca.toml; relative paths are taken from ``base_dir`` (the toml's folder)."""
        tls = doc.get("tls")
        if tls is None:
            return None
        where = f"{source}: [tls]"
        if not isinstance(tls, dict):
            raise ConfigError(f"{where} must be a table with keys {', '.join(TLS_KEYS)}")
        unknown = set(tls) - set(TLS_KEYS)
        if unknown:
            raise ConfigError(f"{where} has unknown keys {sorted(unknown)}; known: {', '.join(TLS_KEYS)}")
        missing = [k for k in TLS_KEYS if k not in tls]
        if missing:
            raise ConfigError(f"{where} lacks {', '.join(missing)}: give "
                              + "; ".join(f"{k} = the path of {_WHAT[k]}" for k in missing)
                              + " (relative to the toml's folder)")
        base = Path(base_dir)
        paths: dict[str, Path] = {}
        for k in TLS_KEYS:
            v = tls[k]
            if not isinstance(v, str) or not v:
                raise ConfigError(f"{where} {k} must be a file path (a non-empty string), got {v!r}")
            p = Path(v).expanduser()
            p = p if p.is_absolute() else base / p
            p = Path(os.path.abspath(p))
            if not p.is_file():
                raise ConfigError(f"{where} {k} = {v!r}: {p} does not exist (or is not a file); "
                                  f"put {_WHAT[k]} there or fix the path (relative to the toml's folder)")
            try:
                with open(p, "rb") as f:
                    f.read(1)
            except OSError as e:
                raise ConfigError(f"{where} {k} = {v!r}: cannot read {p} ({e.strerror}); "
                                  "make it readable by central's user") from None
            paths[k] = p
        out = cls(paths["certificate"], paths["private_key"], paths["root_ca"], source=source)
        out.verify()
        return out

    def verify(self) -> None:
        """:class:`ConfigError` unless the files parse as PEM, the key belongs to the
        certificate, and the certificate chains to ``root_ca`` (a TLS handshake in memory,
        no network; the host name is not checked here: modules check it)."""
        where = f"{self.source}: [tls]"
        server = ssl.SSLContext(ssl.PROTOCOL_TLS_SERVER)
        asked: list[bool] = []

        def no_passphrase() -> bytes:  # never prompt on the terminal for an encrypted key
            asked.append(True)
            return b""

        try:
            server.load_cert_chain(str(self.certificate), str(self.private_key), password=no_passphrase)
        except ssl.SSLError as e:
            if asked:
                raise ConfigError(f"{where}: private_key {self.private_key} is encrypted; zenoh needs it "
                                  "without a passphrase (`openssl pkey -in KEY -out KEY.plain`), readable "
                                  "by central's user only") from None
            raise ConfigError(f"{where}: certificate {self.certificate} and private_key {self.private_key} "
                              f"do not make a key pair ({e.reason or e}); give central's certificate (PEM) "
                              "and the private key it was made with") from None
        client = ssl.SSLContext(ssl.PROTOCOL_TLS_CLIENT)
        client.check_hostname = False
        try:
            client.load_verify_locations(cafile=str(self.root_ca))
        except ssl.SSLError as e:
            raise ConfigError(f"{where}: root_ca {self.root_ca} is not a PEM CA certificate "
                              f"({e.reason or e})") from None
        err = _handshake(server, client)
        if err is not None:
            raise ConfigError(f"{where}: certificate {self.certificate} does not verify against root_ca "
                              f"{self.root_ca} ({err}); modules check central against root_ca, so give the "
                              "CA that signed central's certificate, and a certificate of it that is valid now")

    # -- zenoh ------------------------------------------------------------------------
    def apply_router(self, conf: Any) -> None:
        """Central's zenoh router config: a TLS listener with this certificate and key
        (zenoh 1.x ``transport/link/tls/*``), and TLS as the only link protocol.
        :class:`ConfigError` if ``conf`` already listens on anything but ``tls/``."""
        for endpoint in _listen_endpoints(conf):
            check_listen(self, endpoint)
        conf.insert_json5("transport/link/tls/listen_certificate", json.dumps(str(self.certificate)))
        conf.insert_json5("transport/link/tls/listen_private_key", json.dumps(str(self.private_key)))
        # used by zenoh to verify peers' certificates (mTLS, off: enable_mtls is false)
        conf.insert_json5("transport/link/tls/root_ca_certificate", json.dumps(str(self.root_ca)))
        conf.insert_json5("transport/link/protocols", json.dumps(["tls"]))

    def describe(self) -> str:
        return f"TLS (certificate {self.certificate}, CA {self.root_ca})"


def check_listen(tls: TlsConfig | None, listen: str, source: str = "") -> None:
    """:class:`ConfigError` when ``listen`` and the ``[tls]`` table disagree: TLS needs a
    ``tls/`` endpoint (a plain one would send everything in the clear), and a ``tls/``
    endpoint needs the table (zenoh has no certificate to offer without it)."""
    is_tls = listen.strip().lower().startswith("tls/")
    if tls is not None and not is_tls:
        raise ConfigError(f"{tls.source or source or 'central'}: [tls] is set but central would listen on "
                          f"{listen!r}, not TLS; listen on a tls/ endpoint (--listen tls/<host>:<port> or $TCA_LISTEN), "
                          "or remove the [tls] table")
    if tls is None and is_tls:
        where = f"{source}: " if source else ""
        raise ConfigError(f"{where}--listen {listen!r} is a TLS endpoint but no [tls] table gives central a "
                          "certificate; add [tls] (certificate, private_key, root_ca) to the config file "
                          "(--config or $TCA_CONFIG), or listen on tcp/")


def _listen_endpoints(conf: Any) -> list[str]:
    """The ``listen/endpoints`` already set in ``conf`` (a zenoh.Config, or ConfigPairs)."""
    try:
        if hasattr(conf, "get_json"):
            value = json.loads(conf.get_json("listen/endpoints"))
        else:
            value = next((json.loads(v) for k, v in reversed(list(conf)) if k == "listen/endpoints"), [])
    except (TypeError, ValueError):
        return []
    if isinstance(value, dict):  # per mode: {"router": [...], ...}
        value = [e for v in value.values() if isinstance(v, list) for e in v]
    return [e for e in value if isinstance(e, str)] if isinstance(value, list) else []


def _handshake(server: ssl.SSLContext, client: ssl.SSLContext) -> str | None:
    """Run a TLS handshake between the two contexts in memory; None if it succeeds,
    else the client's reason (e.g. the certificate does not chain to its CA)."""
    s_in, s_out, c_in, c_out = ssl.MemoryBIO(), ssl.MemoryBIO(), ssl.MemoryBIO(), ssl.MemoryBIO()
    srv = server.wrap_bio(s_in, s_out, server_side=True)
    cli = client.wrap_bio(c_in, c_out, server_side=False, server_hostname=None)
    done_c = done_s = False
    for _ in range(20):
        if not done_c:
            try:
                cli.do_handshake()
                done_c = True
            except ssl.SSLWantReadError:
                pass
            except ssl.SSLError as e:
                return getattr(e, "verify_message", None) or e.reason or str(e)
        s_in.write(c_out.read())
        if not done_s:
            try:
                srv.do_handshake()
                done_s = True
            except ssl.SSLWantReadError:
                pass
            except ssl.SSLError as e:
                # the server side fails when the client aborts: the client's reason is the one
                c_in.write(s_out.read())
                try:
                    cli.do_handshake()
                except ssl.SSLError as ce:
                    return getattr(ce, "verify_message", None) or ce.reason or str(ce)
                return e.reason or str(e)
        c_in.write(s_out.read())
        if done_c and done_s:
            return None
    return "the handshake did not finish"
