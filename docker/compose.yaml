# Postgres + the API (no in-process workers) + two worker processes sharing one blob volume.
# Not run in this project's CI (no container runtime there).
#   docker compose -f docker/compose.yaml up --build
# Every API route but health/docs needs a key; create the first (token printed once) with
#   docker compose -f docker/compose.yaml run --rm migrate keys create --back-office
services:
  postgres:
    image: postgres:15
    environment:
      POSTGRES_USER: dashpose
      POSTGRES_PASSWORD: dashpose
      POSTGRES_DB: dashpose
    volumes: [pgdata:/var/lib/postgresql/data]
    healthcheck:
      test: ["CMD-SHELL", "pg_isready -U dashpose"]
      interval: 5s
      retries: 10

  migrate:
    build: { context: .., dockerfile: docker/Dockerfile }
    command: ["migrate"]
    environment: &env
      DASHPOSE_DATABASE_URL: postgres://dashpose:dashpose@postgres:5432/dashpose
      DASHPOSE_DATA_DIR: /data
    volumes: [blobs:/data]
    depends_on: { postgres: { condition: service_healthy } }

  api:
    build: { context: .., dockerfile: docker/Dockerfile }
    command: ["serve", "--workers", "0"]
    environment:
      <<: *env
      DASHPOSE_LISTEN: 0.0.0.0:8080
    ports: ["8080:8080"]
    volumes: [blobs:/data]
    depends_on: { migrate: { condition: service_completed_successfully } }

  worker:
    build: { context: .., dockerfile: docker/Dockerfile }
    command: ["worker", "--workers", "1"]
    environment: *env
    volumes: [blobs:/data]
    deploy: { replicas: 2 }
    stop_grace_period: 45s
    # Workers have no HTTP port; the image's HEALTHCHECK does not apply.
    healthcheck: { disable: true }
    depends_on: { migrate: { condition: service_completed_successfully } }

volumes:
  pgdata:
  blobs:
