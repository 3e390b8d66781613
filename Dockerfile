# One image for the API and the workers (docker-compose.yml picks the command).
FROM python:3.11-slim
ENV PYTHONDONTWRITEBYTECODE=1 PYTHONUNBUFFERED=1 OMP_NUM_THREADS=1
WORKDIR /srv/refit
RUN apt-get update && apt-get install -y --no-install-recommends libgl1 libglib2.0-0 && rm -rf /var/lib/apt/lists/*
COPY pyproject.toml README.md alembic.ini ./
COPY app ./app
COPY workers ./workers
COPY migrations ./migrations
COPY models_store/seed ./models_store/seed
RUN pip install --no-cache-dir "torch>=2.4,<2.14" && pip install --no-cache-dir .
EXPOSE 8000
CMD ["refit", "serve", "--host", "0.0.0.0", "--port", "8000", "--no-worker"]
