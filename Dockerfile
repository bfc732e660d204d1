# One image for both daemons: `orgd --config ...` or `robotd --config ...`.
FROM python:3.11-slim
WORKDIR /app
COPY pyproject.toml README.md ./
COPY chain chain
COPY alloc alloc
COPY orgd orgd
COPY robotd robotd
COPY flotilla flotilla
COPY examples examples
RUN pip install --no-cache-dir .
# REST API and Zenoh
EXPOSE 8000 7447
ENTRYPOINT []
