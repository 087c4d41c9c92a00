# A Python 3.11 base built from Debian's packages, for hosts that cannot pull python:3.11-slim.
# deploy/docker-setup.sh builds it on local/debian:bookworm (debootstrap minbase + docker import)
# with this host's CA bundle as host-ca.crt in the context, and tags it local/python:3.11.
ARG DEBIAN_IMAGE=local/debian:bookworm
FROM ${DEBIAN_IMAGE}
ENV DEBIAN_FRONTEND=noninteractive LANG=C.UTF-8
RUN apt-get update -q \
    && apt-get install -y -q --no-install-recommends \
        python3 python3-venv python-is-python3 ca-certificates \
    && apt-get clean && rm -rf /var/lib/apt/lists/* /var/cache/apt/*.bin
# After ca-certificates: its post-install rewrites the bundle and would drop the host's extra CA.
COPY host-ca.crt /etc/ssl/certs/ca-certificates.crt
ENV PIP_CERT=/etc/ssl/certs/ca-certificates.crt \
    SSL_CERT_FILE=/etc/ssl/certs/ca-certificates.crt \
    REQUESTS_CA_BUNDLE=/etc/ssl/certs/ca-certificates.crt
CMD ["python3"]
