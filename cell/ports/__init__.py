"""The runner's one door to the screens and the line PLC: the change notifier and command port (hub.py), the
PackTags snapshot it serves (snapshot.py), the alarms' times (alarm_history.py) and the operator's console
(console.py); the HMI, OPC UA, Modbus, MQTT and the console all go through it."""
