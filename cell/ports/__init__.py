"""The runner's one door to the screens and the line PLC: the change notifier and command port (hub.py), the
PackTags snapshot it serves (snapshot.py) and the alarms' times (alarm_history.py); the HMI, OPC UA, Modbus
and MQTT all go through it."""
