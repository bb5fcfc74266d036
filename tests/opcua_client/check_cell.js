// Checks the cell's OPC UA server as a line controller would, with node-opcua (a stack other than the
// server's asyncua): refused without a user, finds the unit by its type PackMLBaseObjectType, reads the
// states, the mode, UnitSupportedModes and the PackMLCountDataType counters, subscribes to the state, calls
// the command methods, uses the TR88 handshake, and is refused a method call as a viewer.
// Usage: node check_cell.js CERT.pem KEY.pem [ENDPOINT]   (the client's certificate, URI
// urn:washer-cell:node-opcua-check; users operator/operator and viewer/viewer). Without ENDPOINT it reads it
// from the first line of stdin: started early, node loads its modules while the cell starts.
// Prints one JSON object with what it saw; the pytest test asserts on it.
"use strict";
const {
    AttributeIds,
    BrowseDirection,
    NodeClassMask,
    DataType,
    StatusCodes,
    makeBrowsePath,
    TimestampsToReturn,
    ClientSubscription,
    ClientMonitoredItem,
} = require("node-opcua-client");
const { makeClient, openSession, firstLine, report } = require("./cell_client");
const os = require("os");
const path = require("path");
const fs = require("fs");

const PACKML = "http://opcfoundation.org/UA/PackML/";
const CELL = "urn:washer-cell:packml";
const [certificateFile, privateKeyFile, endpointArg] = process.argv.slice(2);
let endpoint = endpointArg;
const pkiDir = fs.mkdtempSync(path.join(os.tmpdir(), "cell-opcua-pki-"));
const out = { ms: {} };
let t0 = Date.now();
const mark = (what) => (out.ms[what] = Date.now() - t0);

const client = () => makeClient(certificateFile, privateKeyFile, pkiDir);

// The refused logins and the operator share one secure channel (each new channel costs RSA work on both
// sides); the viewer has its own (the server keeps one session per channel).
const channel = client();
const open = (user, password = user, via = channel) => openSession(via, user, password);

const sleep = (ms) => new Promise((r) => setTimeout(r, ms));

async function main() {
    endpoint = endpoint || (await firstLine());
    t0 = Date.now();
    await channel.connect(endpoint);
    // 1. no user: the server offers no anonymous login
    try {
        const { session } = await open(null);
        await session.close();
        out.anonymous = "accepted";
    } catch (err) {
        out.anonymous = "refused: " + err.message.split("\n")[0];
    }
    try {
        const { session } = await open("operator", "wrong-password");
        await session.close();
        out.badPassword = "accepted";
    } catch (err) {
        out.badPassword = "refused: " + err.message.split("\n")[0];
    }
    mark("refusals");

    const { session } = await open("operator");
    try {
        const nsArray = (await session.read({ nodeId: "i=2255", attributeId: AttributeIds.Value })).value.value;
        const pml = nsArray.indexOf(PACKML);
        out.namespaces = { packml: pml, cell: nsArray.indexOf(CELL) };

        // 2. find the unit by its type: the object under Objects whose TypeDefinition is PackMLBaseObjectType
        const objects = await session.browse({
            nodeId: "i=85",
            browseDirection: BrowseDirection.Forward,
            includeSubtypes: true,
            nodeClassMask: NodeClassMask.Object,
            resultMask: 63,
        });
        let unit = null;
        for (const ref of objects.references) {
            const tname = (await session.read({ nodeId: ref.typeDefinition, attributeId: AttributeIds.BrowseName }))
                .value.value;
            if (tname && tname.name === "PackMLBaseObjectType" && tname.namespaceIndex === pml) {
                unit = ref.nodeId.toString();
                out.unit = { nodeId: unit, browseName: ref.browseName.name, typeDefinition: tname.name };
            }
        }
        if (!unit) throw new Error("no object of type PackMLBaseObjectType under Objects");

        const resolve = async (path) => {
            const rel = path.split("/").map((p) => (p.includes(":") ? p : `${pml}:${p}`)).join("/");
            const r = await session.translateBrowsePath(makeBrowsePath(unit, "/" + rel));
            if (r.statusCode !== StatusCodes.Good) throw new Error(`no node ${path}: ${r.statusCode.name}`);
            return r.targets[0].targetId.toString();
        };
        const resolveType = async (name) => {
            // structures are subtypes of Structure (HasSubtype is hierarchical: "/" follows it)
            const r = await session.translateBrowsePath(makeBrowsePath("i=22", `/${pml}:${name}`));
            return r.targets[0].targetId;
        };
        const read = async (path) => {
            const dv = await session.read({ nodeId: await resolve(path), attributeId: AttributeIds.Value });
            return dv.value.value;
        };
        const plain = (v) => JSON.parse(JSON.stringify(v, (k, x) => (typeof x === "bigint" ? Number(x) : x)));
        const BASE = "BaseStateMachine", MACHINE = `${BASE}/MachineState`, EXEC = `${MACHINE}/ExecuteState`;
        const states = async () => ({
            base: (await read(`${BASE}/0:CurrentState`)).text,
            machine: (await read(`${MACHINE}/0:CurrentState`)).text,
            execute: (await read(`${EXEC}/0:CurrentState`)).text,
            number: await read(`${EXEC}/0:CurrentState/0:Number`),
        });

        // 3. state, mode, supported modes, counters
        out.state = await states();
        mark("found");
        out.unitMode = await read("Status/UnitModeCurrent");
        const modesType = await read("Status/UnitSupportedModes");
        const enumName = (await session.read({ nodeId: modesType, attributeId: AttributeIds.BrowseName })).value.value;
        const enumValues = await session.translateBrowsePath(makeBrowsePath(modesType, "/0:EnumValues"));
        const modes = (await session.read({ nodeId: enumValues.targets[0].targetId, attributeId: AttributeIds.Value }))
            .value.value;
        out.unitSupportedModes = {
            dataType: enumName.name,
            modes: modes.map((m) => ({
                value: Array.isArray(m.value) ? m.value[1] : Number(m.value), // Int64 as [high, low]
                name: m.displayName.text,
            })),
        };
        mark("modes");
        out.counters = {};
        for (const name of ["ProdProcessedCount", "ProdDefectiveCount", "ProdConsumedCount"]) {
            const arr = await read(`Admin/${name}`);
            out.counters[name] = plain(arr).map((c) => ({
                ID: c.ID,
                Name: c.name ?? c.Name,
                Unit: (c.unit ?? c.Unit).displayName.text,
                Count: c.count ?? c.Count,
                AccCount: c.accCount ?? c.AccCount,
            }));
        }
        mark("counters");
        out.availableTransitions = [];
        for (const id of await read(`${EXEC}/0:AvailableTransitions`)) {
            out.availableTransitions.push(
                (await session.read({ nodeId: id, attributeId: AttributeIds.BrowseName })).value.value.name
            );
        }
        out.stateCumulativeTimeDims = (
            await session.read({ nodeId: await resolve("Admin/StateCumulativeTime"), attributeId: AttributeIds.Value })
        ).value.dimensions;

        mark("reads");
        // 4. subscribe to the Execute state machine's CurrentState
        const seen = [];
        const sub = ClientSubscription.create(session, {
            requestedPublishingInterval: 50,
            requestedMaxKeepAliveCount: 20,
            publishingEnabled: true,
        });
        const item = ClientMonitoredItem.create(
            sub,
            { nodeId: await resolve(`${EXEC}/0:CurrentState`), attributeId: AttributeIds.Value },
            { samplingInterval: 20, discardOldest: true, queueSize: 50 },
            TimestampsToReturn.Both
        );
        item.on("changed", (dv) => seen.push(dv.value.value ? dv.value.value.text : null));
        const waitFor = async (text, ms = 15000) => {
            let t0 = Date.now();
            while (!seen.includes(text) && Date.now() - t0 < ms) await sleep(20);
            return seen.includes(text);
        };

        // 5. the command methods, on the state machine object that owns each
        const call = async (machine, method, inputArguments = []) => {
            const r = await session.call({
                objectId: machine ? await resolve(machine) : unit,
                methodId: await resolve(machine ? `${machine}/${method}` : method),
                inputArguments,
            });
            return r.statusCode.name;
        };
        out.calls = {};
        out.calls.Hold = await call(EXEC, "Hold");
        out.heldSeen = await waitFor("Held");
        out.calls.StartInHeld = await call(EXEC, "Start"); // the state table refuses it
        seen.length = 0;
        out.calls.Unhold = await call(EXEC, "Unhold");
        out.executeAgainSeen = await waitFor("Execute");
        mark("methods");
        out.countersAfter = plain(await read("Admin/ProdProcessedCount")).map((c) => c.accCount ?? c.AccCount);

        // 6. the TR88 handshake stays: CntrlCmd + CmdChangeRequest in one Write (4 = Hold), then Unhold
        const cmd = async (number) => {
            const [cntrl, request] = [await resolve(`${out.namespaces.cell}:Command/${out.namespaces.cell}:CntrlCmd`),
                await resolve(`${out.namespaces.cell}:Command/${out.namespaces.cell}:CmdChangeRequest`)];
            const st = await session.write([
                { nodeId: cntrl, attributeId: AttributeIds.Value, value: { value: { dataType: DataType.Int32, value: number } } },
                { nodeId: request, attributeId: AttributeIds.Value, value: { value: { dataType: DataType.Boolean, value: true } } },
            ]);
            let t0 = Date.now();
            while (Date.now() - t0 < 10000) {
                const dv = await session.read({ nodeId: request, attributeId: AttributeIds.Value });
                if (dv.value.value === false) break;
                await sleep(30);
            }
            return {
                write: st.map((s) => s.name),
                result: await read(`${out.namespaces.cell}:Command/${out.namespaces.cell}:CommandResult`),
            };
        };
        seen.length = 0;
        out.handshakeHold = await cmd(4);
        out.handshakeHeldSeen = await waitFor("Held");
        out.calls.UnholdAgain = await call(EXEC, "Unhold");
        await waitFor("Execute");

        // 7. the setpoint methods of the unit: speed taken, a mode change outside rest refused
        out.calls.SetMachSpeed = await call("", "SetMachSpeed", [{ dataType: DataType.Float, value: 12.5 }]);
        await sleep(300);
        out.machSpeed = await read("Status/MachSpeed");
        out.calls.SetUnitModeInExecute = await call("", "SetUnitMode", [{ dataType: DataType.Int32, value: 2 }]);
        // SetParameter with PackMLDescriptorDataType[] built from the server's DataTypeDefinition
        try {
            const descriptor = async (id) =>
                session.constructExtensionObject(await resolveType("PackMLDescriptorDataType"), {
                    ID: id, // node-opcua keeps an all-capitals field name as it is
                    name: "TargetParts",
                    value: 10,
                });
            const param = async (id) => ({ dataType: DataType.ExtensionObject, arrayType: 1, value: [await descriptor(id)] });
            out.calls.SetParameter = await call("", "SetParameter", [await param(3)]);
            out.calls.SetParameterUnknown = await call("", "SetParameter", [await param(99)]);
        } catch (err) {
            out.setParameterError = String(err.message).split("\n")[0];
        }
        // only the Command nodes are writable, not even an operator writes a status
        out.operatorWritesStatus = (
            await session.write({
                nodeId: await resolve("Status/MachSpeed"),
                attributeId: AttributeIds.Value,
                value: { value: { dataType: DataType.Float, value: 1 } },
            })
        ).name;
        mark("handshake");
        // 7. a viewer may read but not call
        const viewerChannel = client();
        await viewerChannel.connect(endpoint);
        const viewer = await open("viewer", "viewer", viewerChannel);
        try {
            out.viewerReads = (
                await viewer.session.read({ nodeId: await resolve(`${EXEC}/0:CurrentState`), attributeId: AttributeIds.Value })
            ).value.value.text;
            try {
                const r = await viewer.session.call({
                    objectId: await resolve(EXEC),
                    methodId: await resolve(`${EXEC}/Hold`),
                    inputArguments: [],
                });
                out.viewerHold = r.statusCode.name;
            } catch (err) {
                out.viewerHold = "refused: " + err.message.split("\n")[0];
            }
            try {
                const cntrl = await resolve(`${out.namespaces.cell}:Command/${out.namespaces.cell}:CntrlCmd`);
                out.viewerWrite = (
                    await viewer.session.write({
                        nodeId: cntrl,
                        attributeId: AttributeIds.Value,
                        value: { value: { dataType: DataType.Int32, value: 3 } },
                    })
                ).name;
            } catch (err) {
                out.viewerWrite = "refused: " + err.message.split("\n")[0];
            }
        } finally {
            await viewer.session.close();
            await viewerChannel.disconnect();
        }
        out.stateAfterViewer = (await read(`${EXEC}/0:CurrentState`)).text;
        mark("viewer");

        // 8. Complete (OPC 30050 ToComplete, CntrlCmd 10): the lot ends, the cell then stops serving
        seen.length = 0;
        out.calls.ToComplete = await call(EXEC, "ToComplete");
        out.completingSeen = await waitFor("Completing", 5000);
        out.seen = seen.slice();
        mark("complete");
        await sub.terminate().catch(() => {});
    } finally {
        await session.close().catch(() => {});
        await channel.disconnect().catch(() => {});
    }
}

report(main, out, pkiDir);
