"""`cell packtags map` / `sparkplug`: the PackTags register map of the Modbus TCP server and the alarm numbers
(`map --opcua`: the OPC UA address space, the OPC 30050 unit, instead), and the Sparkplug B metrics published
to the plant's MQTT broker, as served."""

from __future__ import annotations

import argparse

from cell.cli import GROUPS


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "packtags",
        help=GROUPS["packtags"],
        description="PackTags (OPC 30050 / ISA-TR88.00.02) the running cell serves over OPC UA and Modbus TCP "
        "(cell run --opcua / --packtags-modbus, or the config's opcua / packtags_modbus sections).",
    )
    psub = p.add_subparsers(dest="packtags", metavar="WHAT", required=True)
    m = psub.add_parser(
        "map", help="print the Modbus TCP register map and the alarm table (--opcua: the OPC UA nodes)"
    )
    what = m.add_mutually_exclusive_group()
    what.add_argument("--json", action="store_true", help="the map as one JSON object")
    what.add_argument(
        "--opcua", action="store_true", help="the OPC UA address space of the unit (OPC 30050 PackML) instead"
    )
    m.set_defaults(func=_map)
    sp = psub.add_parser(
        "sparkplug", help="print the Sparkplug B metrics published to the plant's MQTT broker"
    )
    sp.set_defaults(func=_sparkplug)


def _sparkplug(_args: argparse.Namespace) -> int:
    from cell.sparkplug.metrics import format_table

    print(format_table())
    return 0


def _map(args: argparse.Namespace) -> int:
    import json
    from dataclasses import asdict

    from cell.core import alarm_actions
    from cell.packtags import modbus_map, plc_orders

    if args.opcua:
        from cell.packtags import opcua_server

        print(
            f"PackTags over OPC UA: the unit, an instance of OPC 30050 PackMLBaseObjectType ({opcua_server.PACKML_NS})."
        )
        print(
            "Every NodeId is a string in the cell's namespace; access r = read, rw = write (operators), call = method"
        )
        print(
            "(operators). Command/ and Lot/ are the cell's own (the ISA-TR88 handshake), the rest is OPC 30050."
        )
        print()
        print(opcua_server.format_address_space())
        return 0
    if args.json:
        print(
            json.dumps(
                {
                    "registers": [asdict(r) for r in modbus_map.REGISTERS],
                    "cmd_results": modbus_map.CMD_RESULTS,
                    "order_results": modbus_map.ORDER_RESULTS,
                    "order_tags": [asdict(t) for t in plc_orders.ORDER_TAGS],
                    "alarms": [asdict(a) for a in alarm_actions.TABLE],
                }
            )
        )
        return 0
    print("PackTags over Modbus TCP: holding registers (read: function 3; write: 6 or 16).")
    print("ref = 1-based reference (mbpoll -r, most PLCs); address = 0-based PDU address;")
    print("uint32 = two registers, high word first; speeds are parts/min x 10.")
    print()
    print(modbus_map.format_map())
    print()
    print(
        "Command handshake: write CntrlCmd and CmdChangeRequest = 1 (e.g. mbpoll -t 4 -r 101 HOST 4 1 for Hold);"
    )
    print("the cell sets CmdChangeRequest back to 0, counts CmdAck up and writes CmdResult.")
    print(
        "Production orders (cell serve): write OrderProductID, OrderLotNumber, OrderQuantity, then Start; the cell"
    )
    print(
        "writes OrderResult and OrderID and sets the order registers back to 0. Where each field comes from:"
    )
    print(plc_orders.format_table())
    print()
    print("Alarm numbers (StopReason, FirstAlarm, OPC UA Admin.Alarm[].ID):")
    print(alarm_actions.format_table())
    return 0
