# Tiny image of the `models-init` service: the served version of the bundled store and the script that copies it
# into the shared `models` volume when that volume is empty (see docker/seed-models.sh).
# Kept apart from the service images so that seeding needs neither CUDA nor torch, whichever
# profile (gpu or cpu) is being brought up.
#   docker build -f docker/models-seed.Dockerfile -t fcgf6d/pose-models-seed .
# Stage 1 picks the served version out of the bundled store (model_store needs only the standard
# library), so the seed holds one version like the service image.
FROM python:3.12.8-slim-bookworm AS pick
ARG SERVED_MODEL=lmo@production
COPY model_store /src/model_store
RUN PYTHONPATH=/src python -m model_store copy /src/model_store/bundled /picked --ref "${SERVED_MODEL}"

FROM busybox:1.36.1
COPY --from=pick --chown=10001:10001 /picked /bundled
COPY --chmod=0755 docker/seed-models.sh /usr/local/bin/seed-models
# Runs as root on purpose: a fresh volume's root folder belongs to root and is handed to the
# pose user (uid 10001) here. The container exits once the copy is done.
ENTRYPOINT ["/usr/local/bin/seed-models"]
CMD ["/bundled", "/store", "10001:10001"]
