# LESV server image: `docker build -f deploy/Dockerfile -t lesv .` from the repository root.
# Models and data are volumes (/models, /data); the ONNX Runtime library is inside.
# Runs as an unprivileged user; configure with /etc/lesv/lesv.toml or LESV_* variables.

FROM rust:1.90-bookworm AS build
WORKDIR /src
COPY . .
RUN cargo build --release --locked --bin lesv

# ONNX Runtime's shared library from the PyPI wheel (the same version the tests use);
# `ort` loads it at run time, so nothing is fetched when the server starts.
FROM python:3.12-slim-bookworm AS onnxruntime
RUN pip download --no-deps --only-binary=:all: onnxruntime==1.31.1 -d /wheel \
 && python -m zipfile -e /wheel/onnxruntime-*.whl /wheel/x \
 && cp /wheel/x/onnxruntime/capi/libonnxruntime.so.* /libonnxruntime.so

FROM debian:bookworm-slim
RUN apt-get update && apt-get install -y --no-install-recommends ca-certificates libgomp1 \
 && rm -rf /var/lib/apt/lists/* \
 && useradd --system --uid 10001 --home-dir /data --shell /usr/sbin/nologin lesv \
 && mkdir -p /data /models /etc/lesv && chown lesv /data
COPY --from=build /src/target/release/lesv /usr/local/bin/lesv
COPY --from=onnxruntime /libonnxruntime.so /usr/local/lib/libonnxruntime.so
COPY deploy/lesv.toml /etc/lesv/lesv.toml
ENV LESV_ONNXRUNTIME=/usr/local/lib/libonnxruntime.so \
    LESV_CONFIG=/etc/lesv/lesv.toml
USER lesv
VOLUME ["/data", "/models"]
EXPOSE 50051 9464
ENTRYPOINT ["/usr/local/bin/lesv"]
CMD ["serve"]
