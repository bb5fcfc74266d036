// What a line PLC needs to order lots from the cell over OPC 30050 with node-opcua: the unit's order nodes
// (SetProduct, SetParameter, the ExecuteState's Start, Command/CommandResult, Admin/Warning[], the TR88 Command
// tags) found by browse path, the PackML structures built, and one order as a PLC sends it (SetProduct with
// TargetParts among its ProcessVariables, SetParameter with the Lot, then Start).
"use strict";
const { AttributeIds, DataType, StatusCodes, makeBrowsePath } = require("node-opcua-client");

const PACKML = "http://opcfoundation.org/UA/PackML/";
const CELL = "urn:washer-cell:packml";
const LOT = 2, TARGET_PARTS = 3; // Parameter[].ID of the lot and the quantity (the cell's Status.Parameter[])

async function orderTools(session) {
    const nsArray = (await session.read({ nodeId: "i=2255", attributeId: AttributeIds.Value })).value.value;
    const pml = nsArray.indexOf(PACKML), cell = nsArray.indexOf(CELL);
    const unit = `ns=${cell};s=WasherCell`;
    const resolve = async (from, p) => {
        const rel = p.split("/").map((x) => (x.includes(":") ? x : `${pml}:${x}`)).join("/");
        const r = await session.translateBrowsePath(makeBrowsePath(from, "/" + rel));
        if (r.statusCode !== StatusCodes.Good) throw new Error(`no node ${p}: ${r.statusCode.name}`);
        return r.targets[0].targetId.toString();
    };
    const typeOf = async (name) =>
        (await session.translateBrowsePath(makeBrowsePath("i=22", `/${pml}:${name}`))).targets[0].targetId;
    const EXEC = await resolve(unit, "BaseStateMachine/MachineState/ExecuteState");
    const MACHINE = await resolve(unit, "BaseStateMachine/MachineState");
    const nodes = {
        setProduct: await resolve(unit, "SetProduct"),
        setParameter: await resolve(unit, "SetParameter"),
        start: await resolve(EXEC, "Start"),
        reset: await resolve(MACHINE, "Reset"),
        executeState: await resolve(EXEC, "0:CurrentState"),
        processed: await resolve(unit, "Admin/ProdProcessedCount"),
        result: await resolve(unit, `${cell}:Command/${cell}:CommandResult`),
        tr88Product: await resolve(unit, `${cell}:Command/${cell}:Product`),
        tr88Parameter: await resolve(unit, `${cell}:Command/${cell}:Parameter`),
        cntrlCmd: await resolve(unit, `${cell}:Command/${cell}:CntrlCmd`),
        cmdChangeRequest: await resolve(unit, `${cell}:Command/${cell}:CmdChangeRequest`),
        warning: await resolve(unit, "Admin/Warning"),
    };
    const descriptorType = await typeOf("PackMLDescriptorDataType");
    const productType = await typeOf("PackMLProductDataType");
    // node-opcua keeps an all-capitals field name (ID) as it is and lowers the first letter of the others
    const descriptor = (id, name, value) => session.constructExtensionObject(descriptorType, { ID: id, name, value });
    const descriptors = async (pairs) => ({
        dataType: DataType.ExtensionObject,
        arrayType: 1,
        value: await Promise.all(pairs.map(([id, name, value]) => descriptor(id, name, value))),
    });
    const product = async (productID, pairs, via = session) => ({
        dataType: DataType.ExtensionObject,
        arrayType: 1,
        value: [
            await via.constructExtensionObject(productType, {
                productID,
                processVariables: await Promise.all(pairs.map(([id, name, value]) => descriptor(id, name, value))),
                ingredients: [],
            }),
        ],
    });
    const call = async (objectId, methodId, inputArguments = [], via = session) =>
        (await via.call({ objectId, methodId, inputArguments })).statusCode.name;
    const read = async (nodeId) => (await session.read({ nodeId, attributeId: AttributeIds.Value })).value.value;
    const warnings = async () =>
        (await read(nodes.warning)).filter((w) => w.trigger ?? w.Trigger).map((w) => w.message ?? w.Message);
    // an order as a PLC sends it: SetProduct, SetParameter, then Start
    const order = async (productID, lot, quantity) => {
        const r = {};
        r.setProduct = await call(unit, nodes.setProduct, [await product(productID, [[TARGET_PARTS, "TargetParts", quantity]])]);
        r.setParameter = await call(unit, nodes.setParameter, [await descriptors([[LOT, "Lot", lot]])]);
        r.start = await call(EXEC, nodes.start);
        r.result = await read(nodes.result);
        r.warnings = await warnings();
        return r;
    };
    return { unit, EXEC, MACHINE, nodes, descriptors, product, call, read, warnings, order, LOT, TARGET_PARTS };
}

module.exports = { orderTools };
