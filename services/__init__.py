"""promptservo: prompt-driven uncalibrated visual servoing.

Rooms (each an independently deployable service, importable without the others' heavy deps):
``bus`` (wire contracts), ``segmenter`` (CLIPUNetr), ``composer`` (mask -> constraints),
``servo`` (Broyden UIBVS), ``sim`` (pymunk planar arm and the tabletop world), ``gateway`` (REST).
"""

__version__ = "0.1.0"
