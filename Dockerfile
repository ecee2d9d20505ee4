# pongbot appliance: loop process + FastAPI (one worker) + Viser 3-D scene.
#
# Build and run on the simulated rig (development mode; the operator token is printed in
# the log unless PONGBOT_OPERATOR_TOKEN is given):
#   docker build -t pongbot .
#   docker run --rm -p 8000:8000 -p 8080:8080 pongbot
#
# Real hardware (production mode: a real token is required, the appliance refuses to start
# with an empty or default one). Put a rig file with the camera and CAN sections set, e.g.
#   [camera.source]
#   type = "opencv"
#   device = 0
#   [can]
#   interface = "socketcan"
#   channel = "can0"
# into ./site and pass the devices through:
#   docker run --rm --network host \
#     --device /dev/video0 \
#     -v "$PWD/site:/app/site:ro" -v pongbot-data:/var/lib/pongbot \
#     -e PONGBOT_CONFIG_PATH=/app/site/rig.toml \
#     -e PONGBOT_OPERATOR_TOKEN=<a long random secret> -e PONGBOT_DEV_MODE=false \
#     pongbot
# --device /dev/video0 hands the V4L2 camera to the container. SocketCAN interfaces are
# network interfaces of the host, so --network host makes can0 visible (bring it up on the
# host first: ip link set can0 up type can bitrate 1000000). With --network host the ports
# are the host's 8000 (operator page, API) and 8080 (3-D scene) directly. The loop
# process raises its priority (PONGBOT_LOOP_PRIORITY, and SCHED_FIFO for its tick thread:
# PONGBOT_LOOP_RT_PRIORITY) only as root or with CAP_SYS_NICE in its effective set;
# --cap-add SYS_NICE does not reach this image's non-root user, so in the container it runs
# at normal priority (its log says so) unless started --user root.
FROM python:3.11-slim

# OpenCV's headless wheel needs glib at run time.
RUN apt-get update \
    && apt-get install -y --no-install-recommends libglib2.0-0 \
    && rm -rf /var/lib/apt/lists/*

# /app: the code and its shipped data (data/colour_lut_sim.npz); /var/lib/pongbot: what the
# appliance writes (calibration and robot-model versions), the volume
RUN useradd --create-home --uid 1000 --user-group pongbot \
    && mkdir -p /app /var/lib/pongbot && chown -R pongbot:pongbot /app /var/lib/pongbot
# video group: access to /dev/video* passed through with --device
RUN usermod -aG video pongbot
WORKDIR /app
COPY --chown=pongbot:pongbot . /app
USER pongbot

# The README's install step, unchanged (the image's Python has venv: no apt step is taken).
RUN bash .ci/install

ENV PONGBOT_HOST=0.0.0.0 \
    PONGBOT_PORT=8000 \
    PONGBOT_VISER_PORT=8080 \
    PONGBOT_DATA_DIR=/var/lib/pongbot \
    PYTHONUNBUFFERED=1
EXPOSE 8000 8080
VOLUME ["/var/lib/pongbot"]

HEALTHCHECK --interval=15s --timeout=5s --start-period=40s --retries=3 \
    CMD [".venv/bin/python", "-c", "import os, sys, urllib.request; h = os.environ.get('PONGBOT_HOST', '0.0.0.0'); h = '127.0.0.1' if h in ('', '0.0.0.0', '::') else h; h = f'[{h}]' if ':' in h else h; r = urllib.request.urlopen(f\"http://{h}:{os.environ.get('PONGBOT_PORT', '8000')}/api/status/health\", timeout=4); sys.exit(0 if r.status == 200 else 1)"]

# SIGTERM (docker stop) parks the robot and shuts down cleanly.
STOPSIGNAL SIGTERM
CMD [".venv/bin/pongbot", "serve"]
