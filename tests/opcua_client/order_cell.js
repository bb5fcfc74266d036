// Orders lots from the served cell as a line PLC would over OPC 30050, with node-opcua (a stack other than the
// server's asyncua): SetProduct (ProductID, TargetParts among its ProcessVariables) and SetParameter (Lot) then
// the ExecuteState's Start; Start(Parameter[]) with the lot in its argument; each refused order's StatusCode,
// Command/CommandResult and the unit's Admin/Warning[]; the ISA-TR88 way (Command.Product[] / Parameter[]
// written, then CntrlCmd Start with CmdChangeRequest); a viewer's SetProduct refused.
// Usage: node order_cell.js CERT.pem KEY.pem < ENDPOINT-LINE  (users operator/operator and viewer/viewer).
// Prints one JSON object with what it saw; the pytest test asserts on it.
"use strict";
const { AttributeIds, DataType } = require("node-opcua-client");
const { makeClient, openSession, firstLine, report } = require("./cell_client");
const { orderTools } = require("./order_tools");
const os = require("os");
const path = require("path");
const fs = require("fs");

const [certificateFile, privateKeyFile] = process.argv.slice(2);
const pkiDir = fs.mkdtempSync(path.join(os.tmpdir(), "cell-opcua-order-pki-"));
const out = { orders: {}, ms: {} };
const sleep = (ms) => new Promise((r) => setTimeout(r, ms));
const t0 = Date.now();
const mark = (what) => (out.ms[what] = Date.now() - t0);

async function main() {
    const endpoint = await firstLine();
    mark("endpoint");
    const channel = makeClient(certificateFile, privateKeyFile, pkiDir);
    await channel.connect(endpoint);
    const { session } = await openSession(channel, "operator");
    try {
        const { unit, EXEC, nodes, descriptors, product, call, read, warnings, order, LOT, TARGET_PARTS } =
            await orderTools(session);
        mark("session");
        out.orders.unknownProduct = await order(99, 4712, 3);
        out.orders.accepted = await order(1, 4711, 3);
        // Start(Parameter[]) (OPC 30050 6.7.10): the lot and quantity in Start's own argument; a taken lot id
        out.orders.duplicateLot = {
            setProduct: await call(unit, nodes.setProduct, [await product(1, [])]),
            start: await call(EXEC, nodes.start, [await descriptors([[LOT, "Lot", 4711], [TARGET_PARTS, "TargetParts", 3]])]),
            result: await read(nodes.result),
            warnings: await warnings(),
        };
        // the ISA-TR88 way: Command.Product[] and Command.Parameter[] written, then CntrlCmd 2 (Start) with
        // CmdChangeRequest, all in one Write
        const value = (v) => ({ value: v });
        const written = await session.write([
            { nodeId: nodes.tr88Product, attributeId: AttributeIds.Value, value: value(await product(1, [[TARGET_PARTS, "TargetParts", 2]])) },
            { nodeId: nodes.tr88Parameter, attributeId: AttributeIds.Value, value: value(await descriptors([[LOT, "Lot", 4714]])) },
            { nodeId: nodes.cntrlCmd, attributeId: AttributeIds.Value, value: value({ dataType: DataType.Int32, value: 2 }) },
            { nodeId: nodes.cmdChangeRequest, attributeId: AttributeIds.Value, value: value({ dataType: DataType.Boolean, value: true }) },
        ]);
        const t1 = Date.now();
        while ((await read(nodes.cmdChangeRequest)) !== false && Date.now() - t1 < 30000) await sleep(30);
        out.orders.tr88 = {
            write: written.map((st) => st.name),
            result: await read(nodes.result),
            productAfter: (await read(nodes.tr88Product)).length,
        };
        out.orders.badQuantity = await order(1, 4713, 2.5);
        // a parameter that is no order field: refused, nothing staged
        out.setParameterRobotSpeed = await call(unit, nodes.setParameter, [await descriptors([[4, "RobotSpeed", 50]])]);

        mark("orders");
        // a viewer may not order
        const viewerChannel = makeClient(certificateFile, privateKeyFile, pkiDir);
        await viewerChannel.connect(endpoint);
        const viewer = await openSession(viewerChannel, "viewer");
        // the server answers a refused call with a service fault, which node-opcua throws
        const refused = (p) => p.catch((err) => "refused: " + String(err.message).split("\n")[0]);
        try {
            const args = [await product(1, [[TARGET_PARTS, "TargetParts", 3]], viewer.session)];
            out.viewerSetProduct = await refused(call(unit, nodes.setProduct, args, viewer.session));
            out.viewerStart = await refused(call(EXEC, nodes.start, [], viewer.session));
        } finally {
            await viewer.session.close();
            await viewerChannel.disconnect();
        }
        mark("viewer");
    } finally {
        await session.close().catch(() => {});
        await channel.disconnect().catch(() => {});
    }
}

report(main, out, pkiDir);
