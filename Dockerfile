# One image for the API and the workers (docker-compose.yml picks the command). The image holds the
# installed wheel only (migrations, alembic.ini and the seed registry are package data): no checkout.
FROM python:3.11-slim AS build
WORKDIR /src
COPY pyproject.toml setup.py MANIFEST.in README.md ./
COPY app ./app
COPY workers ./workers
COPY migrations ./migrations
COPY models_store/seed ./models_store/seed
RUN pip install --no-cache-dir "setuptools>=77" wheel && pip wheel --no-deps --no-build-isolation -w /dist .

# REFIT_ENV=production: the service refuses SQLite, an empty broker and weak secrets (docker-compose.yml
# provides PostgreSQL and Redis); for a one-container try, run with -e REFIT_ENV=development.
FROM python:3.11-slim
ENV PYTHONDONTWRITEBYTECODE=1 PYTHONUNBUFFERED=1 OMP_NUM_THREADS=1 REFIT_ENV=production \
    REFIT_DATA_DIR=/data REFIT_STORE_DIR=/data/store
RUN apt-get update && apt-get install -y --no-install-recommends libgl1 libglib2.0-0 && rm -rf /var/lib/apt/lists/* \
    && useradd --create-home --uid 1000 refit && mkdir -p /data && chown refit /data
COPY --from=build /dist /dist
# The CPU build of torch first, so that the range in pyproject does not pull the CUDA one.
RUN pip install --no-cache-dir --index-url https://download.pytorch.org/whl/cpu "torch>=2.4,<2.14" \
    && pip install --no-cache-dir /dist/*.whl && rm -rf /dist
USER refit
WORKDIR /data
VOLUME ["/data"]
EXPOSE 8000
ENTRYPOINT ["refit"]
CMD ["serve", "--host", "0.0.0.0", "--port", "8000", "--no-worker"]
