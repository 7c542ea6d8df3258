# phasematch: a build stage (torch, CPU) that can build a bundle, and a runtime stage
# with the server extra only (no torch). No Docker engine runs on the development
# machines, so every RUN step calls a script of the repo that CI runs too.
#
#   docker build -t phasematch .                          # runtime image, bundle mounted
#   docker run -p 8000:8000 -v $PWD/bundle:/bundle:ro phasematch
#   docker build --build-arg BAKE_BUNDLE=demo -t phasematch:demo .   # bundle baked in

ARG PYTHON=python:3.11-slim

FROM ${PYTHON} AS build
WORKDIR /src
COPY pyproject.toml README.md ./
COPY src ./src
COPY scripts ./scripts
COPY requirements ./requirements
# PyPI's Linux torch wheel is the CUDA build (several GB); pass an index of CPU-only
# wheels here to keep the build stage small. RUN steps see build arguments as env vars.
ARG PIP_EXTRA_INDEX_URL=
RUN scripts/install.sh build
ARG BAKE_BUNDLE=none
RUN mkdir -p /bundle && if [ "$BAKE_BUNDLE" = "demo" ]; then scripts/build-bundle.sh /bundle; fi

FROM ${PYTHON} AS runtime
WORKDIR /app
COPY pyproject.toml README.md ./
COPY src ./src
COPY scripts ./scripts
COPY requirements ./requirements
RUN scripts/install.sh server
RUN useradd --create-home --uid 10001 phasematch
COPY --from=build --chown=phasematch /bundle /bundle
USER phasematch
ENV PHASEMATCH_HOST=0.0.0.0 PHASEMATCH_PORT=8000
EXPOSE 8000
VOLUME ["/bundle"]
HEALTHCHECK --interval=10s --timeout=5s --start-period=20s --retries=3 \
  CMD ["python3", "scripts/healthcheck.py"]
ENTRYPOINT ["phasematch", "serve", "/bundle"]
