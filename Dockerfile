# needlebench on the embedded simulated bench. Real devices need their buses passed in
# (e.g. --network host for CAN/SocketCAN, --device for serial trackers and the frame grabber).
FROM python:3.11-slim

ENV PYTHONDONTWRITEBYTECODE=1 \
    PYTHONUNBUFFERED=1 \
    PIP_NO_CACHE_DIR=1

WORKDIR /app
COPY pyproject.toml README.md ./
COPY backend ./backend
COPY hardware ./hardware
COPY configs ./configs
COPY frontend_static ./frontend_static
RUN pip install -e .

# console + REST, and the viser 3D view
EXPOSE 8000 8080
# Bound to every address, the server refuses to start open: it prints an admin token once
# (or set NEEDLEBENCH_OPERATOR_TOKEN, or tokens in the bench file: README, "Access control")
CMD ["needlebench", "serve", "--host", "0.0.0.0", "--generate-token"]
