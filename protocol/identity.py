"""Who a client is on the secure profile: the common name (CN) of the certificate its zenoh config
presents. The router's access control binds a worker id to that CN (deploy/make-secure.py), so a
worker with a certificate takes its CN as its id unless told otherwise.

Read with no dependency beyond the standard library: the PEM's DER is walked just far enough to
reach the subject's CN (X.509: Certificate -> tbsCertificate -> subject -> the attribute 2.5.4.3).
"""
from __future__ import annotations

import base64
import json
import re
from pathlib import Path

_PEM = re.compile(rb"-----BEGIN CERTIFICATE-----(.+?)-----END CERTIFICATE-----", re.S)
_CN = bytes([0x55, 0x04, 0x03])  # OID 2.5.4.3, commonName
_STRINGS = {0x0C: "utf-8", 0x13: "ascii", 0x16: "ascii", 0x14: "latin-1", 0x1E: "utf-16-be"}


class CertificateError(ValueError):
    """A file that is no PEM certificate this reader understands."""


def _tlv(data: bytes, at: int) -> tuple[int, int, int]:
    """(tag, start of the value, end of the value) of the DER element at `at`."""
    if at + 2 > len(data):
        raise CertificateError("truncated DER")
    tag, n = data[at], data[at + 1]
    at += 2
    if n & 0x80:
        k = n & 0x7F
        if not 0 < k <= 4 or at + k > len(data):
            raise CertificateError("bad DER length")
        n, at = int.from_bytes(data[at:at + k], "big"), at + k
    if at + n > len(data):
        raise CertificateError("truncated DER")
    return tag, at, at + n


def _children(data: bytes, start: int, end: int) -> list[tuple[int, int, int]]:
    out, at = [], start
    while at < end:
        tag, s, e = _tlv(data, at)
        out.append((tag, s, e))
        at = e
    return out


def common_name(pem: bytes) -> str | None:
    """The subject's CN of the first certificate in `pem`, or None if its subject has none."""
    m = _PEM.search(pem)
    if m is None:
        raise CertificateError("no PEM certificate")
    try:
        der = base64.b64decode(b"".join(m.group(1).split()), validate=True)
    except ValueError:
        raise CertificateError("the PEM certificate is not valid base64") from None
    tag, s, e = _tlv(der, 0)
    (tbs_tag, ts, te), *_ = _children(der, s, e)
    fields = _children(der, ts, te)
    if tag != 0x30 or tbs_tag != 0x30 or not fields:
        raise CertificateError("not an X.509 certificate")
    if fields[0][0] == 0xA0:  # [0] version: present in v3 certificates
        fields = fields[1:]
    if len(fields) < 5:
        raise CertificateError("not an X.509 certificate")
    _, ss, se = fields[4]  # serialNumber, signature, issuer, validity, subject
    for _set_tag, rs, re_ in _children(der, ss, se):  # RelativeDistinguishedName: a SET of attributes
        for _seq_tag, as_, ae in _children(der, rs, re_):
            (oid_tag, os_, oe), (vtag, vs, ve), *_ = _children(der, as_, ae)
            if oid_tag == 0x06 and der[os_:oe] == _CN:
                return der[vs:ve].decode(_STRINGS.get(vtag, "utf-8"), errors="replace")
    return None


def presents_certificate(conf) -> bool:
    """Whether a zenoh config presents a client certificate (transport/link/tls/connect_certificate)."""
    return bool(json.loads(conf.get_json("transport/link/tls/connect_certificate")))


def certificate_name(conf) -> str | None:
    """The CN of the client certificate a zenoh config presents (transport/link/tls/connect_certificate),
    or None when it presents none (the plain profile). CertificateError or OSError when it names a
    file that cannot be read as a certificate."""
    if not presents_certificate(conf):
        return None
    return common_name(Path(json.loads(conf.get_json("transport/link/tls/connect_certificate"))).read_bytes())
