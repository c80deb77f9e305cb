# clearance: the collision server daemon (and every other `clearance` command).
# Build:  docker build -t clearance .
# Run:    docker run --rm --network host clearance serve --listen tcp/0.0.0.0:7447
FROM python:3.11-slim-bookworm

# gcc and the Python headers build the one C extension (the dual-tree kernel).
RUN apt-get update \
 && apt-get install -y --no-install-recommends build-essential \
 && rm -rf /var/lib/apt/lists/*

WORKDIR /opt/clearance
COPY pyproject.toml setup.py README.md ./
COPY proto ./proto
COPY server ./server
COPY client ./client
COPY controller ./controller
RUN pip install --no-cache-dir '.[server,ros2]' \
 && apt-get purge -y build-essential && apt-get autoremove -y

# Clouds put at run time are stored here; mount a volume to keep them.
VOLUME /var/lib/clearance
EXPOSE 7447
ENTRYPOINT ["clearance"]
CMD ["serve", "--listen", "tcp/0.0.0.0:7447", "--store", "/var/lib/clearance"]
