// A changeover ordered by a line PLC over OPC 30050 with node-opcua (a stack other than the server's asyncua):
// an order of ProductID A (SetProduct, SetParameter, Start), the MachineState's Reset, the lot watched to its
// end (ExecuteState Idle again, Admin/ProdProcessedCount up by its quantity), then an order of ProductID B,
// watched to its end too. Usage: node changeover_cell.js CERT.pem KEY.pem A:LOT:QTY B:LOT:QTY < ENDPOINT-LINE
// (user operator/operator). Prints one JSON object with what it saw; the pytest test asserts on it.
"use strict";
const { makeClient, openSession, firstLine, report } = require("./cell_client");
const { orderTools } = require("./order_tools");
const os = require("os");
const path = require("path");
const fs = require("fs");

const [certificateFile, privateKeyFile, ...orderArgs] = process.argv.slice(2);
const orders = orderArgs.map((a) => a.split(":").map(Number));
const pkiDir = fs.mkdtempSync(path.join(os.tmpdir(), "cell-opcua-changeover-pki-"));
const out = { orders: [], ms: {} };
const sleep = (ms) => new Promise((r) => setTimeout(r, ms));
const t0 = Date.now();
const mark = (what) => (out.ms[what] = Date.now() - t0);

async function main() {
    const endpoint = await firstLine();
    const channel = makeClient(certificateFile, privateKeyFile, pkiDir);
    await channel.connect(endpoint);
    const { session } = await openSession(channel, "operator");
    try {
        const { MACHINE, nodes, call, read, order } = await orderTools(session);
        const processed = async () =>
            (await read(nodes.processed)).reduce((n, c) => n + Number(c.accCount ?? c.AccCount), 0);
        const state = async () => (await read(nodes.executeState)).text;
        // the lot is over when the unit rests in Idle again with its parts counted
        const waitLotDone = async (count, ms = 150000) => {
            const t1 = Date.now();
            const seen = [];
            while (Date.now() - t1 < ms) {
                const [s, n] = [await state(), await processed()];
                if (seen[seen.length - 1] !== s) seen.push(s);
                if (s === "Idle" && n >= count) return { seen, processed: n };
                await sleep(50);
            }
            throw new Error(`lot not done in ${ms} ms: states ${seen.join(" ")}, processed ${await processed()}`);
        };
        let count = await processed();
        out.stateBefore = await state();
        for (const [i, [productID, lot, quantity]] of orders.entries()) {
            const r = await order(productID, lot, quantity);
            if (i === 0) r.reset = await call(MACHINE, nodes.reset); // the unit starts from Stopped
            count += quantity;
            mark(`ordered${i}`);
            Object.assign(r, await waitLotDone(count));
            mark(`done${i}`);
            out.orders.push(r);
        }
    } finally {
        await session.close().catch(() => {});
        await channel.disconnect().catch(() => {});
    }
}

report(main, out, pkiDir);
