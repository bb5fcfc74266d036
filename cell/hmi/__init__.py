"""The operator's web HMI (Starlette on uvicorn, in the runner's event loop): overview, cameras, pallet,
parts, alarms and the lot report, with live updates by server-sent events."""
