// What the node-opcua checks of the cell share: a client as a line controller opens one (Basic256Sha256
// SignAndEncrypt with the certificate the test made, URI urn:washer-cell:node-opcua-check; the cell's
// self-signed server certificate accepted), a user-name session on it, and the endpoint read from stdin.
"use strict";
const { OPCUAClient, MessageSecurityMode, SecurityPolicy, UserTokenType, DataTypeExtractStrategy } =
    require("node-opcua-client");
const { OPCUACertificateManager } = require("node-opcua-certificate-manager");

function makeClient(certificateFile, privateKeyFile, pkiDir) {
    return OPCUAClient.create({
        applicationName: "washer-cell-check",
        applicationUri: "urn:washer-cell:node-opcua-check",
        securityMode: MessageSecurityMode.SignAndEncrypt,
        securityPolicy: SecurityPolicy.Basic256Sha256,
        endpointMustExist: false,
        connectionStrategy: { maxRetry: 0, initialDelay: 100 },
        requestedSessionTimeout: 30000,
        certificateFile,
        privateKeyFile,
        // read the PackML structures' DataTypeDefinition when first met, not every type of the server up front
        dataTypeExtractStrategy: DataTypeExtractStrategy.Lazy,
        clientCertificateManager: new OPCUACertificateManager({
            rootFolder: pkiDir,
            automaticallyAcceptUnknownCertificate: true, // the cell's certificate is self-signed
        }),
    });
}

// a session of `user` (null: anonymous) on a connected client
async function openSession(via, user, password = user) {
    const identity = user
        ? { type: UserTokenType.UserName, userName: user, password }
        : { type: UserTokenType.Anonymous };
    return { session: await via.createSession(identity) };
}

// the first line of stdin: started early, node loads its modules while the cell starts
async function firstLine() {
    let text = "";
    for await (const chunk of process.stdin) {
        text += chunk;
        if (text.includes("\n")) break;
    }
    return text.split("\n")[0].trim();
}

// run `main`, then print `out` as one JSON line (with the error, if one) and exit 0 / 1; the pytest test asserts
// on that line
function report(main, out, pkiDir) {
    const fs = require("fs");
    main()
        .finally(() => fs.rmSync(pkiDir, { recursive: true, force: true }))
        .then(() => {
            console.log(JSON.stringify(out));
            process.exit(0);
        })
        .catch((err) => {
            out.error = String(err && err.stack ? err.stack : err);
            console.log(JSON.stringify(out));
            process.exit(1);
        });
}

module.exports = { makeClient, openSession, firstLine, report };
