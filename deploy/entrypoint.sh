#!/bin/sh
# Entrypoint of every promptservo image: `promptservo ARGS...` (python -m services).
# With no arguments it runs the image's own service ($PROMPTSERVO_SERVICE) the way compose does:
# the router listening on tcp/0.0.0.0:7447, every other service a client of tcp/router:7447.
set -e
if [ "$#" -eq 0 ]; then
    bus="--mode client --connect tcp/router:7447 --no-multicast --connect-wait 60"
    case "$PROMPTSERVO_SERVICE" in
        router) set -- router --listen tcp/0.0.0.0:7447 --no-multicast ;;
        sim) set -- sim serve --metrics-port 9100 $bus ;;
        gateway) set -- gateway --host 0.0.0.0 --port 8000 $bus ;;
        segmenter) set -- segmenter --device cpu --metrics-port 9100 $bus ;;
        *) set -- "$PROMPTSERVO_SERVICE" --metrics-port 9100 $bus ;;
    esac
fi
exec python -m services "$@"
