"""The line's OPC-UA endpoint secured, on loopback (docs/deployment.md, "Security"): anonymous clients and
channels without security refused, wrong passwords and untrusted certificates refused, roles (an operator
cannot write), one writer (the lease) and the intruder alarm; the powers stay what the controller set.
Certificates are made once for the module (RSA-2048, about 0.2 s each).  Needs the deploy extra."""

import asyncio
import dataclasses

import numpy as np
import pytest

pytest.importorskip("asyncua")

from asyncua import Client, ua  # noqa: E402

from jaxforge.deploy.nodes import NAMESPACE_URI, OBJECT, SETPOINTS  # noqa: E402
from jaxforge.deploy.plc import TwinPLC  # noqa: E402
from jaxforge.deploy.security import (CONTROLLER_URI, SERVER_URI, ClientSecurity, PasswordFile, Pki,  # noqa: E402
                                      ServerSecurity, check_password, hash_password)
from jaxforge.experiment import Experiment, build_env  # noqa: E402

PASSWORDS = {"controller": "ctl-secret-1", "standby": "stb-secret-1", "op": "op-secret-1", "eng": "eng-secret-1"}


@pytest.fixture(scope="module")
def pki(tmp_path_factory):
    """The PLC, the controller, an operator's client and a rogue client (certificate trusted by nobody); each
    trusted peer explicitly, and the users of the line."""
    root = tmp_path_factory.mktemp("pki")
    apps = {name: Pki(root / name) for name in ("plc", "controller", "operator", "rogue", "lost")}
    for name, p in apps.items():
        p.ensure(f"jaxforge {name}", SERVER_URI if name == "plc" else CONTROLLER_URI)
    for name in ("controller", "operator", "lost"):
        apps["plc"].trust(apps[name].cert, name)
    for name in ("controller", "operator", "rogue"):  # "lost" trusts no PLC
        apps[name].trust(apps["plc"].cert, "plc")
    users = PasswordFile(root / "users.txt")
    for name, role in (("controller", "controller"), ("standby", "controller"), ("op", "operator"),
                       ("eng", "engineer")):
        users.add(name, role, PASSWORDS[name])
    return apps, PasswordFile(root / "users.txt")


@pytest.fixture(scope="module")
def plc(pki, free_endpoint):
    apps, users = pki
    cfg = Experiment().replace(line=dict(segments=10), env=dict(scenario="nominal"))
    env, params = build_env(cfg, "nominal", safety_filter="off")
    return TwinPLC(env, params, endpoint=free_endpoint(), speedup=50.0, seed=0,
                   security=ServerSecurity(pki=apps["plc"], users=users))


def client_for(plc, apps, app="controller", user="controller", password=None, policy="Basic256Sha256"):
    return ClientSecurity(pki=apps[app], user=user, password=PASSWORDS.get(user) if password is None else password,
                          policy=policy)


async def connect(plc, security):
    client = Client(plc.endpoint, timeout=2)
    await security.apply(client)
    await client.connect()
    return client


async def nodes(client, *names):
    idx = await client.get_namespace_index(NAMESPACE_URI)
    obj = await client.nodes.objects.get_child(f"{idx}:{OBJECT}")
    return [await obj.get_child(f"{idx}:{n}") for n in names]


def serve(plc, body, timeout=60):
    async def main():
        await plc.start_server()
        line = asyncio.create_task(plc.run())
        try:
            return await body()
        finally:
            line.cancel()
            await plc.stop_server()

    return asyncio.run(asyncio.wait_for(main(), timeout))


def test_password_file_holds_salted_hashes_and_refuses_bad_lines(tmp_path):
    a, b = hash_password("same-password"), hash_password("same-password")
    assert a != b and a.startswith("scrypt$") and "same-password" not in a  # salted
    assert check_password("same-password", a) and not check_password("other-password", a)
    users = PasswordFile(tmp_path / "users.txt")
    users.add("op", "operator", "op-secret-1")
    assert PasswordFile(tmp_path / "users.txt").role("op", "op-secret-1") == "operator"
    assert PasswordFile(tmp_path / "users.txt").role("op", "wrong") is None
    with pytest.raises(ValueError, match="role must be one of"):
        users.add("x", "admin", "long-enough")
    with pytest.raises(ValueError, match="at least 8"):
        users.add("x", "operator", "short")
    (tmp_path / "bad.txt").write_text("op admin scrypt$1\n")
    with pytest.raises(ValueError, match="bad.txt, line 1"):
        PasswordFile(tmp_path / "bad.txt")


def test_the_endpoint_offers_signed_and_encrypted_channels_and_user_names_only(plc, pki):
    async def body():
        async with Client(plc.endpoint, timeout=2):  # a session on a channel without security: none offered
            pass
    # An ordinary client without security finds no endpoint for it: none is offered.
    with pytest.raises(ua.UaError, match="No matching endpoints"):
        serve(plc, body)

    async def endpoints():
        return await Client(plc.endpoint, timeout=2).connect_and_get_server_endpoints()

    eps = serve(plc, endpoints)
    assert {(e.SecurityPolicyUri.split("#")[1], e.SecurityMode) for e in eps} == {
        ("Basic256Sha256", ua.MessageSecurityMode.SignAndEncrypt),
        ("Aes256_Sha256_RsaPss", ua.MessageSecurityMode.SignAndEncrypt)}
    assert {t.TokenType for e in eps for t in e.UserIdentityTokens} == {ua.UserTokenType.UserName}
    assert all(e.Server.ApplicationUri == SERVER_URI for e in eps)


def test_anonymous_and_none_policy_clients_are_refused_by_the_server(plc, monkeypatch):
    """A client that ignores the endpoints and asks for a session on a channel without security: anonymous is
    refused at activation, a user with the right password gets nothing but discovery; both raise the alarm."""
    def none_endpoint(endpoints, security_mode, policy_uri):
        ep = dataclasses.replace(endpoints[0], SecurityMode=ua.MessageSecurityMode.None_, SecurityPolicyUri=policy_uri)
        ep.UserIdentityTokens = [ua.UserTokenPolicy(PolicyId=p, TokenType=t, SecurityPolicyUri=policy_uri)
                                 for p, t in (("anonymous", ua.UserTokenType.Anonymous),
                                              ("username", ua.UserTokenType.UserName))]
        return ep

    monkeypatch.setattr(Client, "find_endpoint", staticmethod(none_endpoint))
    n0 = len(plc.intrusions)

    async def body():
        with pytest.raises(ua.UaStatusCodeError, match="BadIdentityTokenRejected"):
            await Client(plc.endpoint, timeout=2).connect()
        client = Client(plc.endpoint, timeout=2)
        client.set_user("controller")
        client.set_password(PASSWORDS["controller"])
        await client.connect()
        try:
            with pytest.raises(ua.UaStatusCodeError, match="BadUserAccessDenied"):
                await client.nodes.objects.get_children()
            with pytest.raises(ua.UaStatusCodeError, match="BadUserAccessDenied"):
                await client.uaclient.write_attributes([ua.NodeId(1, 2)], [ua.DataValue(ua.Variant(0.0))],
                                                       ua.AttributeIds.Value)
        finally:
            await client.disconnect()

    serve(plc, body)
    texts = [t for _, t in plc.intrusions[n0:]]
    assert texts[0] == "anonymous login refused" and "without security" in texts[1], texts
    assert plc.alarm_intruder and plc.setpoint_writes == 0


def test_wrong_passwords_and_untrusted_certificates_are_refused(plc, pki):
    apps, _ = pki
    n0 = len(plc.intrusions)

    async def body():
        for user, password in (("controller", "wrong-password"), ("nobody", "any-password"), ("admin", "admin")):
            with pytest.raises(ua.UaStatusCodeError, match="BadUserAccessDenied"):
                await connect(plc, client_for(plc, apps, user=user, password=password))
        # The right password from a client whose certificate the PLC does not trust.
        with pytest.raises(ua.UaStatusCodeError, match="BadCertificateUntrusted"):
            await connect(plc, client_for(plc, apps, app="rogue"))
        # The PLC trusts this controller, which has not been given the PLC's certificate: it refuses the server.
        with pytest.raises(ua.UaStatusCodeError, match="BadCertificateUntrusted"):
            await connect(plc, client_for(plc, apps, app="lost"))
        for policy in ("Basic256Sha256", "Aes256Sha256RsaPss"):  # and the right ones connect
            client = await connect(plc, client_for(plc, apps, policy=policy))
            await client.disconnect()

    serve(plc, body)
    texts = [t for _, t in plc.intrusions[n0:]]
    assert texts[:3] == ["login refused for user 'controller'", "login refused for user 'nobody'",
                         "login refused for user 'admin'"]
    assert texts[3].startswith("untrusted certificate") and len(texts) == 4, texts
    assert len(list(apps["plc"].rejected.glob("*.der"))) == 1  # kept for a person to look at
    assert list(apps["lost"].rejected.glob("*.der"))  # the controller kept the PLC's it refused


def test_roles_and_the_lease_keep_the_powers_the_controller_set(plc, pki):
    """The controller takes the lease and sets the powers; an operator cannot write; a second controller
    (another user, or the same user with another id) is refused the lease and the setpoints; an engineer sets
    a parameter; a rogue writer without the lease does not keep the watchdog alive; every refusal counts."""
    apps, _ = pki
    n0 = len(plc.intrusions)
    powers = [0.1e6, 0.25e6, 0.4e6]

    async def body():
        ctl = await connect(plc, client_for(plc, apps))
        op = await connect(plc, client_for(plc, apps, app="operator", user="op"))
        standby = await connect(plc, client_for(plc, apps, user="standby"))
        eng = await connect(plc, client_for(plc, apps, app="operator", user="eng"))
        try:
            sp = await nodes(ctl, *SETPOINTS, "ControllerId", "ControllerHeartbeat")
            assert [r.name for r in await ctl.write_values(sp[3:] + sp[:3], ["line-1", 1] + powers)] == ["Good"] * 5
            period = plc.period / plc.speedup

            async def heartbeat():  # the controller's cycle: its id and heartbeat every control period
                for k in range(2, 10 ** 6):
                    await ctl.write_values(sp[3:], ["line-1", k])
                    await asyncio.sleep(period / 2)

            beat = asyncio.create_task(heartbeat())
            refused = []
            for client in (op, standby, eng):
                s = await nodes(client, *SETPOINTS)
                refused += [r.name for r in await client.write_values(s, [0.0] * 3, raise_on_partial_error=False)]
            assert refused == ["BadUserAccessDenied"] * 3 + ["BadLocked"] * 6  # role; then the lease
            for client, cid in ((standby, "line-2"), (op, "line-2")):
                lease = await nodes(client, "ControllerId", "ControllerHeartbeat")
                res = await client.write_values(lease, [cid, 5], raise_on_partial_error=False)
                assert [r.name for r in res] == (["BadLocked"] * 2 if client is standby
                                                 else ["BadUserAccessDenied"] * 2)
            # The same user under another id is another controller.
            ctl2 = await connect(plc, client_for(plc, apps))
            try:
                res = await ctl2.write_values(await nodes(ctl2, "ControllerId"), ["line-2"],
                                              raise_on_partial_error=False)
                assert res[0].name == "BadLocked"
            finally:
                await ctl2.disconnect()
            # Parameters are the engineer's.
            recipe = (await nodes(eng, "RecipePower3"))[0]
            assert (await eng.write_values([recipe], [0.15e6]))[0].is_good()
            res = await ctl.write_values(await nodes(ctl, "RecipePower3"), [0.3e6], raise_on_partial_error=False)
            assert res[0].name == "BadUserAccessDenied" and plc.recipe_w[0] == 0.15e6
            assert await ctl.read_values(sp[:3]) == powers and list(plc.setpoints) == powers
            assert plc.lease["id"] == "line-1" and not plc.watchdog_tripped
            # The controller goes quiet; a rogue writer (the standby, no lease) writes every half period: the
            # watchdog trips all the same (3 periods = 0.3 s at speed-up 50), and the lease lapses.
            beat.cancel()
            hb = await nodes(standby, *SETPOINTS, "ControllerHeartbeat")
            for _ in range(10):
                await standby.write_values(hb, [0.0, 0.0, 0.0, 99], raise_on_partial_error=False)
                await asyncio.sleep(period / 2)
            alarm = (await nodes(op, "AlarmWatchdog", "ControllerId"))
            assert await op.read_values(alarm) == [True, ""]
            assert list(plc.setpoints) == powers  # never the rogue's 0 W
            # A lapsed lease is free: the standby takes the line.
            lease = await nodes(standby, "ControllerId", "ControllerHeartbeat", *SETPOINTS)
            assert all(r.is_good() for r in await standby.write_values(lease, ["line-2", 1, 0.2e6, 0.2e6, 0.2e6]))
            await asyncio.sleep(period)
            assert not plc.watchdog_tripped and plc.lease["id"] == "line-2"
            return await (await nodes(op, "AlarmText"))[0].read_value()
        finally:
            for c in (ctl, op, standby, eng):
                await c.disconnect()

    alarm_text = serve(plc, body)
    texts = [t for _, t in plc.intrusions[n0:]]
    # 3 role + 6 lease (setpoints) + 2 lease asks + op's 2 + ctl2's + ctl's parameter + 10 x 4 rogue writes
    assert len(texts) == 3 + 6 + 2 + 2 + 1 + 1 + 40, texts
    assert plc.alarm_intruder and "intruder" in alarm_text
    np.testing.assert_allclose(plc.setpoints, 0.2e6)


def test_an_engineer_resets_the_intruder_alarm_an_operator_cannot(plc, pki):
    apps, _ = pki
    plc.alarm_intruder = True

    async def body():
        op = await connect(plc, client_for(plc, apps, app="operator", user="op"))
        eng = await connect(plc, client_for(plc, apps, app="operator", user="eng"))
        try:
            res = await op.write_values(await nodes(op, "AlarmIntruder"), [False], raise_on_partial_error=False)
            assert res[0].name == "BadUserAccessDenied" and plc.alarm_intruder
            assert (await eng.write_values(await nodes(eng, "AlarmIntruder"), [False]))[0].is_good()
            await asyncio.sleep(0.2)
            return await (await nodes(op, "AlarmIntruder"))[0].read_value()
        finally:
            await op.disconnect()
            await eng.disconnect()

    assert serve(plc, body) is False and not plc.alarm_intruder


def test_secure_controllers_one_drives_the_line_the_second_is_refused_until_the_first_stops(plc, pki, tiny_run,
                                                                                            tmp_path):
    """Two edge controllers over Basic256Sha256 / Aes256Sha256RsaPss: the first takes the lease and drives the
    line, the second's writes are refused (its log says so, nothing written) and it takes over once the first
    has stopped and its lease has lapsed."""
    from jaxforge.deploy.edge import EdgeController, PolicyModel, events_path

    apps, _ = pki
    model = PolicyModel.load(tiny_run[0])
    first = EdgeController(model, endpoint=plc.endpoint, log_csv=tmp_path / "first.csv", request_timeout=2.0,
                           max_backoff=0.2, security=client_for(plc, apps), controller_id="line-1")
    second = EdgeController(model, endpoint=plc.endpoint, log_csv=tmp_path / "second.csv", request_timeout=2.0,
                            max_backoff=0.2, security=client_for(plc, apps, user="standby",
                                                                 policy="Aes256Sha256RsaPss"),
                            controller_id="line-2")
    writes = []

    async def body():
        a = asyncio.create_task(first.run())
        while len(first.latencies_ms) < 3:
            await asyncio.sleep(0.02)
        b = asyncio.create_task(second.run())
        while len(second.latencies_ms) < 10:
            await asyncio.sleep(0.02)
        writes.append(plc.setpoint_writes)
        assert plc.lease["id"] == "line-1"
        first.stop()
        await asyncio.wait_for(a, 10)
        while not (plc.lease_alive and plc.lease["id"] == "line-2"):
            await asyncio.sleep(0.02)
        n = len(second.latencies_ms)
        while len(second.latencies_ms) < n + 5:
            await asyncio.sleep(0.02)
        second.stop()
        await asyncio.wait_for(b, 10)

    serve(plc, body, timeout=120)
    import csv

    rows = [r["status"] for r in csv.DictReader(open(tmp_path / "second.csv"))]
    assert rows[0] == "lease refused (BadLocked): nothing written" and rows[-1] == "ok", rows
    assert all(r["setpoint_3_w"] == "" for r in csv.DictReader(open(tmp_path / "second.csv"))
               if r["status"].startswith("lease refused"))
    assert all(r["status"] == "ok" for r in csv.DictReader(open(tmp_path / "first.csv")))
    events = [e["event"] for e in csv.DictReader(open(events_path(tmp_path / "second.csv")))]
    assert any("refused the lease" in e for e in events) and any("lease taken" in e for e in events), events
    assert writes[0] >= 3 * 10  # the first's every cycle
    print(f"secure control-cycle latency: median {np.median(first.latencies_ms):.1f} ms, "
          f"p95 {np.percentile(first.latencies_ms, 95):.1f} ms over {len(first.latencies_ms)} cycles")


def test_cli_makes_certificates_trusts_peers_adds_users_and_refuses_a_control_without_a_password(tmp_path,
                                                                                                 capsys, monkeypatch):
    from jaxforge.deploy.cli import PASSWORD_ENV, main

    plc_dir, ctl_dir = tmp_path / "plc", tmp_path / "controller"
    assert main(["certs", "--app", "plc", "--pki", str(plc_dir), "--host", "plc.example"]) == 0
    assert main(["certs", "--app", "controller", "--pki", str(ctl_dir),
                 "--trust", str(plc_dir / "own" / "cert.der")]) == 0
    assert main(["certs", "--app", "plc", "--pki", str(plc_dir), "--trust", str(ctl_dir / "own" / "cert.der")]) == 0
    out = capsys.readouterr().out
    assert "made" in out and "kept" in out  # made once, kept on the second call
    assert (ctl_dir / "trusted" / "plc.der").read_bytes() == (plc_dir / "own" / "cert.der").read_bytes()
    assert (plc_dir / "trusted" / "controller.der").is_file() and oct((plc_dir / "own" / "key.pem").stat().st_mode)[-3:] == "600"
    (tmp_path / "pw").write_text("ctl-secret-1\n")
    users = tmp_path / "users.txt"
    assert main(["user", "add", "controller", "--role", "controller", "--users", str(users),
                 "--password-file", str(tmp_path / "pw")]) == 0
    assert PasswordFile(users).role("controller", "ctl-secret-1") == "controller"
    assert "ctl-secret-1" not in users.read_text()
    assert main(["user", "list", "--users", str(users)]) == 0 and "controller controller" in capsys.readouterr().out
    monkeypatch.delenv(PASSWORD_ENV, raising=False)
    assert main(["control", str(tmp_path / "no-run"), "--pki", str(ctl_dir)]) == 2
    assert "no password for user 'controller'" in capsys.readouterr().err
    assert main(["serve-twin", "--users", str(tmp_path / "none.txt")]) == 2
    assert "no users in" in capsys.readouterr().err
