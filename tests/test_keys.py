"""``empathic keys init|issue``: a study's CA and per-role certificates (app/live/security.py).

Table-driven bad inputs (each exit 2, one ``empathic: error: <file>: <what>`` line, nothing
changed), the files' modes under any umask, what the certificates hold, and what ``apply_tls``
refuses before zenoh sees it.
"""

from __future__ import annotations

import contextlib
import os
import stat
from collections.abc import Callable
from pathlib import Path

import pytest

pytest.importorskip("cryptography")


def _snapshot(root: Path) -> dict[str, tuple[int, bytes | None]]:
    out = {}
    for p in sorted(root.rglob("*")):
        st = p.lstat()
        data = p.read_bytes() if stat.S_ISREG(st.st_mode) and os.access(p, os.R_OK) else None
        out[str(p.relative_to(root))] = (stat.S_IMODE(st.st_mode), data)
    return out


@contextlib.contextmanager
def _umask(mask: int):
    old = os.umask(mask)
    try:
        yield
    finally:
        os.umask(old)


@pytest.fixture
def keys(tmp_path, cli):
    d = tmp_path / "keys"
    assert cli("keys", "init", d)[0] == 0
    return d


def _init(d: Path, cli) -> Path:
    assert cli("keys", "init", d)[0] == 0
    return d


Setup = Callable[[Path, object], list[str]]


def _existing_ca(t: Path, cli) -> list[str]:
    return ["keys", "init", str(_init(t / "k", cli))]


def _existing_pair(t: Path, cli) -> list[str]:
    d = _init(t / "k", cli)
    assert cli("keys", "issue", d, "agent")[0] == 0
    return ["keys", "issue", str(d), "agent"]


def _unknown_role(t: Path, cli) -> list[str]:
    return ["keys", "issue", str(_init(t / "k", cli)), "rogue"]


def _file_as_dir(t: Path, cli) -> list[str]:
    (t / "k").write_text("a file")
    return ["keys", "init", str(t / "k")]


def _file_as_issue_dir(t: Path, cli) -> list[str]:
    (t / "k").write_text("a file")
    return ["keys", "issue", str(t / "k"), "game"]


def _missing_parent(t: Path, cli) -> list[str]:
    return ["keys", "init", str(t / "no" / "k")]


def _missing_dir(t: Path, cli) -> list[str]:
    return ["keys", "issue", str(t / "k"), "game"]


def _open_dir(t: Path, cli) -> list[str]:
    (t / "k").mkdir(mode=0o755)
    os.chmod(t / "k", 0o755)
    return ["keys", "init", str(t / "k")]


def _unreadable_dir(t: Path, cli) -> list[str]:
    d = _init(t / "k", cli)
    os.chmod(d, 0o300)  # writable, not readable
    return ["keys", "issue", str(d), "game"]


def _symlink_dir(t: Path, cli) -> list[str]:
    d = _init(t / "k", cli)
    (t / "link").symlink_to(d)
    return ["keys", "issue", str(t / "link"), "game"]


def _no_ca_key(t: Path, cli) -> list[str]:
    d = _init(t / "k", cli)
    (d / "ca.key").unlink()  # a node's machine: ca.pem only
    return ["keys", "issue", str(d), "game"]


def _garbage_ca_key(t: Path, cli) -> list[str]:
    d = _init(t / "k", cli)
    (d / "ca.key").write_bytes(bytes(range(256)))
    return ["keys", "issue", str(d), "game"]


def _foreign_ca_key(t: Path, cli) -> list[str]:
    d, other = _init(t / "k", cli), _init(t / "other", cli)
    (d / "ca.key").write_bytes((other / "ca.key").read_bytes())
    return ["keys", "issue", str(d), "game"]


def _fifo_ca_pem(t: Path, cli) -> list[str]:
    d = _init(t / "k", cli)
    (d / "ca.pem").unlink()
    os.mkfifo(d / "ca.pem")
    return ["keys", "issue", str(d), "game"]


def _symlink_output(t: Path, cli) -> list[str]:
    d = _init(t / "k", cli)
    (t / "precious").write_text("precious")
    (d / "game.key").symlink_to(t / "precious")
    return ["keys", "issue", str(d), "game", "--force"]


def _bad_host(t: Path, cli) -> list[str]:
    return ["keys", "issue", str(_init(t / "k", cli)), "game", "--host", "not a host!"]


def _days_beyond_ca(t: Path, cli) -> list[str]:
    from app.live import security

    d = _init(t / "k", cli)
    key, cert = security.make_ca(days=10)
    (d / "ca.key").write_bytes(security._pem_key(key))
    (d / "ca.pem").write_bytes(security._pem_cert(cert))
    return ["keys", "issue", str(d), "game", "--days", "30"]


BAD: dict[str, tuple[Setup, str]] = {
    "init over an existing CA": (_existing_ca, "ca.key: exists; use --force"),
    "issue over an existing pair": (_existing_pair, "agent.key: exists; use --force"),
    "an unknown role": (_unknown_role, "role 'rogue': unknown"),
    "a file as DIR (init)": (_file_as_dir, "not a folder"),
    "a file as DIR (issue)": (_file_as_issue_dir, "not a folder"),
    "DIR's parent missing": (_missing_parent, "does not exist"),
    "DIR missing (issue)": (_missing_dir, "no such keys folder"),
    "DIR open to others": (_open_dir, "open to other users (mode 0755)"),
    "DIR unreadable": (_unreadable_dir, "not readable and writable"),
    "DIR a symlink": (_symlink_dir, "symbolic link"),
    "no CA key": (_no_ca_key, "ca.key: no CA key"),
    "a garbage CA key": (_garbage_ca_key, "ca.key: not an unencrypted PEM private key"),
    "another CA's key": (_foreign_ca_key, "ca.key: does not belong to ca.pem"),
    "ca.pem a FIFO": (_fifo_ca_pem, "ca.pem: the CA certificate (ca.pem) is not a regular"),
    "an output that is a symlink": (_symlink_output, "game.key: exists and is not a regular"),
    "a bad --host": (_bad_host, "--host 'not a host!': not an IP address or a DNS name"),
    "--days beyond the CA": (_days_beyond_ca, "would outlive the CA"),
}


@pytest.mark.parametrize("name", list(BAD))
def test_bad_keys_inputs_are_refused_and_change_nothing(name, tmp_path, cli):
    if name == "DIR unreadable" and os.geteuid() == 0:
        pytest.skip("root reads any folder")
    setup, expected = BAD[name]
    argv = setup(tmp_path, cli)
    before = _snapshot(tmp_path)
    code, out, err = cli(*argv)
    assert code == 2, (out, err)
    lines = [line for line in err.splitlines() if line.startswith("empathic: error: ")]
    assert len(lines) == 1 and expected in lines[0], err
    assert "internal error" not in err
    assert _snapshot(tmp_path) == before
    assert not list(tmp_path.rglob(".*.tmp"))


@pytest.mark.parametrize("mask", [0o000, 0o022, 0o077])
@pytest.mark.parametrize("how", ["functions", "cli"])
def test_keys_are_0600_and_the_folder_0700_under_any_umask(mask, how, tmp_path, cli):
    # the command line runs under its own umask: the functions are tested under the shell's
    from app.live import security

    d = tmp_path / "keys"
    with _umask(mask):
        if how == "cli":
            assert cli("keys", "init", d)[0] == 0
        else:
            security.init_keys(d)
        for role in security.ROLES:
            if how == "cli":
                code, _, err = cli("keys", "issue", d, role)
                assert code == 0, err
            else:
                security.issue_keys(d, role)
    assert stat.S_IMODE(d.stat().st_mode) == 0o700
    names = sorted(p.name for p in d.iterdir())
    expected = ["ca.key", "ca.pem"] + [f"{r}.{x}" for r in security.ROLES for x in ("key", "pem")]
    assert names == sorted(expected)
    for p in d.iterdir():
        mode = stat.S_IMODE(p.stat().st_mode)
        if p.suffix == ".key":
            assert mode == 0o600, (p, oct(mode))
        else:
            assert mode & 0o022 == 0 and mode & 0o600 == 0o600, (p, oct(mode))


def test_force_replaces_a_pair_and_init_force_makes_a_new_ca(keys, cli):
    assert cli("keys", "issue", keys, "game")[0] == 0
    old = (keys / "game.pem").read_bytes()
    assert cli("keys", "issue", keys, "game", "--force")[0] == 0
    assert (keys / "game.pem").read_bytes() != old
    ca = (keys / "ca.pem").read_bytes()
    assert cli("keys", "init", keys, "--force")[0] == 0
    assert (keys / "ca.pem").read_bytes() != ca
    assert stat.S_IMODE((keys / "ca.key").stat().st_mode) == 0o600
    assert not list(keys.glob(".*"))


def test_a_certificate_names_its_role_hosts_and_uses(keys, cli):
    import ipaddress

    from cryptography import x509
    from cryptography.x509.oid import ExtendedKeyUsageOID, NameOID

    code, out, err = cli("keys", "issue", keys, "hub", "--host", "10.0.0.5", "--host", "Hub.Lab")
    assert code == 0, err
    assert "hub.key" in out and "hub.pem" in out
    cert = x509.load_pem_x509_certificate((keys / "hub.pem").read_bytes())
    ca = x509.load_pem_x509_certificate((keys / "ca.pem").read_bytes())
    assert [a.value for a in cert.subject.get_attributes_for_oid(NameOID.COMMON_NAME)] == ["hub"]
    cert.verify_directly_issued_by(ca)
    san = cert.extensions.get_extension_for_class(x509.SubjectAlternativeName).value
    assert san.get_values_for_type(x509.IPAddress) == [ipaddress.ip_address("10.0.0.5")]
    assert san.get_values_for_type(x509.DNSName) == ["hub.lab"]
    eku = cert.extensions.get_extension_for_class(x509.ExtendedKeyUsage).value
    assert set(eku) == {ExtendedKeyUsageOID.SERVER_AUTH, ExtendedKeyUsageOID.CLIENT_AUTH}
    assert not cert.extensions.get_extension_for_class(x509.BasicConstraints).value.ca
    assert ca.extensions.get_extension_for_class(x509.BasicConstraints).value.ca
    # the default hosts: this machine
    assert cli("keys", "issue", keys, "agent")[0] == 0
    cert = x509.load_pem_x509_certificate((keys / "agent.pem").read_bytes())
    san = cert.extensions.get_extension_for_class(x509.SubjectAlternativeName).value
    assert san.get_values_for_type(x509.DNSName) == ["localhost"]
    assert san.get_values_for_type(x509.IPAddress) == [ipaddress.ip_address("127.0.0.1")]


def test_the_help_gives_the_recipe(cli):
    code, out, _ = cli("keys", "issue", "--help")
    assert code == 0
    flat = " ".join(out.split())
    assert "once per study" in flat and "once per node role" in flat
    assert "never leaves the experimenter's machine" in flat


# --- apply_tls: what a node refuses before zenoh sees it ----------------------------------


def _node_dir(keys: Path, tmp: Path, role: str, cli) -> Path:
    """A node machine's folder: ca.pem and the role's pair, no CA key."""
    assert cli("keys", "issue", keys, role)[0] == 0
    d = tmp / f"{role}-machine"
    d.mkdir(mode=0o700)
    for name in ("ca.pem", f"{role}.pem", f"{role}.key"):
        fd = os.open(d / name, os.O_WRONLY | os.O_CREAT, 0o600)
        with os.fdopen(fd, "wb") as f:
            f.write((keys / name).read_bytes())
    return d


def test_apply_tls_inserts_the_role_pair(keys, tmp_path, cli):
    zenoh = pytest.importorskip("zenoh")
    from app.live import security

    d = _node_dir(keys, tmp_path, "agent", cli)
    config = zenoh.Config()
    security.apply_tls(config, d, "agent")
    tls = security.tls_config(security.tls_files(d, "agent"))
    assert tls["enable_mtls"] is True
    assert tls["root_ca_certificate"] == str((d / "ca.pem").resolve())
    assert (
        tls["connect_certificate"] == tls["listen_certificate"] == str((d / "agent.pem").resolve())
    )
    assert (
        tls["connect_private_key"] == tls["listen_private_key"] == str((d / "agent.key").resolve())
    )
    assert '"enable_mtls":true' in config.get_json("transport/link/tls").replace(" ", "")


def _bad_tls(kind: str, d: Path, keys: Path) -> str:
    """Spoil node folder ``d`` (role agent) as ``kind``; returns the role to ask for."""
    if kind == "no ca.pem":
        (d / "ca.pem").unlink()
    elif kind == "no certificate":
        (d / "agent.pem").unlink()
    elif kind == "no key":
        (d / "agent.key").unlink()
    elif kind == "another role's pair":
        return "game"
    elif kind == "a key open to others":
        os.chmod(d / "agent.key", 0o644)
    elif kind == "a garbage certificate":
        (d / "agent.pem").write_bytes(b"-----BEGIN CERTIFICATE-----\nxx\n")
    elif kind == "the key of another certificate":
        (d / "agent.key").write_bytes((keys / "ca.key").read_bytes())
    elif kind == "a certificate of another CA":
        from app.live import security

        (d / "ca.pem").write_bytes(security._pem_cert(security.make_ca()[1]))
    elif kind == "the certificate renamed to another role":
        os.rename(d / "agent.pem", d / "game.pem")
        os.rename(d / "agent.key", d / "game.key")
        return "game"
    elif kind == "a folder as the key":
        (d / "agent.key").unlink()
        (d / "agent.key").mkdir()
    elif kind == "no such folder":
        return "agent:missing"
    return "agent"


TLS_BAD = {
    "no ca.pem": "ca.pem: no CA certificate",
    "no certificate": "agent.pem: no certificate of the agent node",
    "no key": "agent.key: no private key of the agent node",
    "another role's pair": "game.pem: no certificate of the game node",
    "a key open to others": "agent.key: the private key is open to other users (mode 0644)",
    "a garbage certificate": "agent.pem: not a PEM certificate",
    "the key of another certificate": "agent.key: does not belong to agent.pem",
    "a certificate of another CA": "agent.pem: not signed by the CA of ca.pem",
    "the certificate renamed to another role": "game.pem: issued for 'agent', not 'game'",
    "a folder as the key": "agent.key: the private key of the agent node",
    "no such folder": "no such keys folder",
}


@pytest.mark.parametrize("kind", list(TLS_BAD))
def test_apply_tls_refuses_unusable_files(kind, keys, tmp_path, cli):
    zenoh = pytest.importorskip("zenoh")
    from app.errors import is_known_error
    from app.live import security

    d = _node_dir(keys, tmp_path, "agent", cli)
    role = _bad_tls(kind, d, keys)
    if role == "agent:missing":
        d, role = tmp_path / "nowhere", "agent"
    with pytest.raises(security.SecurityError) as e:
        security.apply_tls(zenoh.Config(), d, role)
    assert TLS_BAD[kind] in str(e.value), str(e.value)
    assert is_known_error(e.value)


def test_the_access_control_table_keeps_screen_from_the_agent():
    from app.live import security

    acl = security.access_control("s1")
    assert acl["default_permission"] == "deny" and acl["enabled"] is True
    agent_rules = {r["id"]: r for r in acl["rules"] if r["id"].startswith("agent ")}
    received = [
        k
        for r in agent_rules.values()
        if r["flows"] == ["egress"] and "put" in r["messages"]
        for k in r["key_exprs"]
    ]
    assert received == ["empathic/s1/game/**", "empathic/s1/camera/**"]
    assert not any("screen" in k for r in agent_rules.values() for k in r["key_exprs"])
    sent = {
        role: [k for r in acl["rules"] if r["id"] == f"{role} ingress put" for k in r["key_exprs"]]
        for role in security.ACCESS
    }
    assert sent == {
        "game": ["empathic/s1/game/**", "empathic/s1/screen/**"],
        "reaction": ["empathic/s1/camera/**"],
        "agent": ["empathic/s1/agent/**"],
        "recorder": [],
    }
    with pytest.raises(ValueError):
        security.access_control("a/b")  # a session id is one key chunk
