"""An MES's client of the cell's order API, built from the OpenAPI document the cell serves: the document is
checked against the OpenAPI 3.1 specification (openapi-spec-validator), each call is found by its
``operationId`` (method, path, parameters, security), its body is checked against the operation's request
schema before it is sent and the reply against the response schema of its status (openapi-schema-validator),
so a client written from the document alone talks to the cell. Nothing in it knows the cell's URLs."""

from __future__ import annotations

import base64
import json
import urllib.error
import urllib.parse
import urllib.request

from openapi_schema_validator import OAS31Validator
from openapi_spec_validator import validate

_TIMEOUT_S = 10.0


class MesClient:
    def __init__(self, base: str, user: str, password: str, *, schema_path: str = "api/openapi.json") -> None:
        self.base = base.rstrip("/")
        with urllib.request.urlopen(f"{self.base}/{schema_path}", timeout=_TIMEOUT_S) as r:
            self.doc = json.loads(r.read())
        validate(self.doc)  # raises where the document is no valid OpenAPI 3.1
        self.operations = {
            op["operationId"]: (method.upper(), path, op)
            for path, item in self.doc["paths"].items()
            for method, op in item.items()
        }
        self._credentials = base64.b64encode(f"{user}:{password}".encode()).decode()

    def schema(self, name: str) -> dict:
        """A component schema of the document."""
        return self.doc["components"]["schemas"][name]

    def _check(self, schema: dict, value) -> None:
        # the component references resolve against the document's own root
        OAS31Validator({**schema, "components": self.doc["components"]}).validate(value)

    def call(self, operation_id: str, body=None, **params) -> tuple[int, object]:
        """(HTTP status, the JSON reply) of the operation, its path and query parameters from ``params``."""
        method, path, op = self.operations[operation_id]
        query = {}
        for p in op.get("parameters", []):
            if p["name"] not in params:
                assert not p.get("required"), f"{operation_id}: parameter {p['name']} is required"
                continue
            if p["in"] == "path":
                path = path.replace("{" + p["name"] + "}", urllib.parse.quote(str(params[p["name"]])))
            elif p["in"] == "query":
                query[p["name"]] = params[p["name"]]
        url = self.base + path + ("?" + urllib.parse.urlencode(query) if query else "")
        data = None
        req_body = op.get("requestBody")
        if body is not None:
            assert req_body is not None, f"{operation_id} takes no body"
            self._check(req_body["content"]["application/json"]["schema"], body)
            data = json.dumps(body).encode()
        else:
            assert not (req_body or {}).get("required"), f"{operation_id} needs a body"
        req = urllib.request.Request(url, data=data, method=method)
        security = op.get("security", self.doc.get("security", []))
        if any("basic" in s for s in security):
            req.add_header("Authorization", "Basic " + self._credentials)
        if data is not None:
            req.add_header("Content-Type", "application/json")
        try:
            with urllib.request.urlopen(req, timeout=_TIMEOUT_S) as r:
                status, reply = r.status, json.loads(r.read())
        except urllib.error.HTTPError as exc:
            status, reply = exc.code, json.loads(exc.read())
        documented = op["responses"].get(str(status))
        assert documented is not None, f"{operation_id}: status {status} is not in the document: {reply}"
        schema = documented.get("content", {}).get("application/json", {}).get("schema")
        if schema is not None:
            self._check(schema, reply)
        return status, reply
