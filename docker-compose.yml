# The tile service with its store on a named volume, and a fleet replay against it.
#   docker compose up server               # the service alone, on :8080
#   docker compose run --rm fleet          # 8 simulated vehicles, then the lost-update audit

services:
  server:
    build: .
    image: neural-map-prior:latest
    command: ["nmp-server", "--store", "/data/store", "--host", "0.0.0.0", "--port", "8080"]
    environment:
      NMP_SERVER_MAX_BODY_BYTES: ${NMP_SERVER_MAX_BODY_BYTES:-67108864}
    ports:
      - "${NMP_SERVER_PORT:-8080}:8080"
    volumes:
      - nmp-store:/data
    healthcheck:
      test: ["CMD", "python", "-c", "import urllib.request; urllib.request.urlopen('http://127.0.0.1:8080/healthz', timeout=2)"]
      interval: 5s
      timeout: 3s
      retries: 12
      start_period: 10s
    restart: unless-stopped

  fleet:
    image: neural-map-prior:latest
    depends_on:
      server:
        condition: service_healthy
    command:
      - nmp-client
      - fleet
      - examples/straight-road/scene.json
      - --vehicles
      - "${NMP_FLEET_VEHICLES:-8}"
      - --server
      - http://server:8080
      - --out
      - /out/fleet
      # The server made its signing key in the store (no key configured); this simulated fleet, run by
      # the operator, mints each vehicle a token with it. Real vehicles get tokens from nmp-server token issue.
      - --signing-key
      - /data/store/_nmp_auth/signing-key.pem
    volumes:
      - ./out:/out
      - nmp-store:/data:ro
    profiles: ["fleet"]

volumes:
  nmp-store:
