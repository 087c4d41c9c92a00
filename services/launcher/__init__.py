"""The launcher room: ``promptservo up`` (every service as its own process, supervised), the
service commands (``promptservo segmenter|composer|servo|sim``) and the demo client.

``supervisor`` is standard library only; ``up`` adds the bus probes; ``demo`` speaks plain HTTP.
"""
