"""The gateway room: the REST API (FastAPI) in front of the bus.

``settings`` (GatewaySettings), ``registry`` (the pure task registry), ``bus`` (the GatewayBus
protocol and an in-memory bus), ``models`` (request/response bodies), ``app`` (create_app) and
``zenoh_bus`` (the bus over Zenoh) are imported by name, so importing this package costs
nothing. Nothing here imports torch.
"""
