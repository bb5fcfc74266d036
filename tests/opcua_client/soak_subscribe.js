// A line controller's long subscription, with node-opcua (a stack other than the server's asyncua), for
// `cell bench soak`: logs in as operator (SignAndEncrypt), subscribes to the unit's counters and state and
// keeps the session for as long as it runs. Prints one JSON line per REPORT_S seconds (notifications so far,
// keep-alives, whether the session and subscription are up) and a last line when stdin closes.
// Usage: node soak_subscribe.js CERT.pem KEY.pem ENDPOINT
"use strict";
const {
    OPCUAClient,
    MessageSecurityMode,
    SecurityPolicy,
    UserTokenType,
    AttributeIds,
    TimestampsToReturn,
    ClientSubscription,
    ClientMonitoredItem,
} = require("node-opcua-client");
const { OPCUACertificateManager } = require("node-opcua-certificate-manager");
const os = require("os");
const path = require("path");
const fs = require("fs");
try {
    // a loaded machine answers slowly: a late reply is not a lost session
    require("node-opcua-secure-channel").ClientSecureChannelLayer.defaultTransactionTimeout = 120000;
} catch (e) { /* the client's own default (15 s) */ }

const CELL = "urn:washer-cell:packml";
const REPORT_S = 5;
const NODES = [
    "WasherCell.Admin.ProdProcessedCount",
    "WasherCell.Admin.ProdDefectiveCount",
    "WasherCell.Status.UnitModeCurrent",
    "WasherCell.Status.CurMachSpeed",
    "WasherCell.BaseStateMachine.MachineState.ExecuteState.CurrentState",
];
const [certificateFile, privateKeyFile, endpoint] = process.argv.slice(2);
const out = { notifications: 0, keepalives: 0, items: {}, events: [], session_up: false, subscription_up: false };
const t0 = Date.now();
const event = (what) => out.events.push({ t_s: (Date.now() - t0) / 1000, what });
const line = (final) => console.log(JSON.stringify({ t_s: (Date.now() - t0) / 1000, final, ...out }));

async function main() {
    const client = OPCUAClient.create({
        applicationName: "washer-cell-soak",
        applicationUri: "urn:washer-cell:node-opcua-check",
        securityMode: MessageSecurityMode.SignAndEncrypt,
        securityPolicy: SecurityPolicy.Basic256Sha256,
        endpointMustExist: false,
        connectionStrategy: { maxRetry: 0, initialDelay: 100 },
        requestedSessionTimeout: 60000,
        defaultTransactionTimeout: 120000,
        keepSessionAlive: true,
        certificateFile,
        privateKeyFile,
        clientCertificateManager: new OPCUACertificateManager({
            rootFolder: fs.mkdtempSync(path.join(os.tmpdir(), "cell-opcua-soak-pki-")),
            automaticallyAcceptUnknownCertificate: true, // the cell's certificate is self-signed
        }),
    });
    client.on("connection_lost", () => event("connection_lost"));
    client.on("connection_reestablished", () => event("connection_reestablished"));
    client.on("backoff", () => event("backoff"));
    await client.connect(endpoint);
    const session = await client.createSession({ type: UserTokenType.UserName, userName: "operator", password: "operator" });
    out.session_up = true;
    session.on("session_closed", () => { out.session_up = false; event("session_closed"); });
    session.on("keepalive_failure", () => event("keepalive_failure"));
    const ns = (await session.read({ nodeId: "i=2255", attributeId: AttributeIds.Value })).value.value.indexOf(CELL);
    const sub = ClientSubscription.create(session, {
        requestedPublishingInterval: 250,
        requestedLifetimeCount: 120,
        requestedMaxKeepAliveCount: 10,
        publishingEnabled: true,
    });
    sub.on("started", () => { out.subscription_up = true; event("subscription_started"); line(false); });
    sub.on("keepalive", () => out.keepalives++);
    sub.on("terminated", () => { out.subscription_up = false; event("subscription_terminated"); });
    sub.on("internal_error", (err) => event("subscription_error: " + err.message));
    for (const name of NODES) {
        const item = ClientMonitoredItem.create(
            sub,
            { nodeId: `ns=${ns};s=${name}`, attributeId: AttributeIds.Value },
            { samplingInterval: 100, discardOldest: true, queueSize: 10 },
            TimestampsToReturn.Both
        );
        out.items[name] = 0;
        item.on("changed", () => { out.notifications++; out.items[name]++; });
        item.on("err", (msg) => { out.items[name] = "error: " + msg; });
    }
    const timer = setInterval(() => line(false), REPORT_S * 1000);
    process.stdin.resume();
    process.stdin.on("end", async () => {
        clearInterval(timer);
        line(true);
        try { await sub.terminate(); await session.close(); await client.disconnect(); } catch (e) { /* the cell went first */ }
        process.exit(0);
    });
}

main().catch((err) => {
    event("error: " + err.message.split("\n")[0]);
    line(true);
    process.exit(1);
});
