# The kcfed image used by deploy/docker-compose.yml (build from the repository root):
#   docker build -f deploy/Dockerfile -t kcfed .
FROM python:3.11-slim
RUN apt-get update && apt-get install -y --no-install-recommends libgl1 libglib2.0-0 \
    && rm -rf /var/lib/apt/lists/*
WORKDIR /opt/kcfed
COPY pyproject.toml README.md ./
COPY kcfed ./kcfed
RUN pip install --no-cache-dir --extra-index-url https://download.pytorch.org/whl/cpu .
RUN useradd --system --create-home kcfed
USER kcfed
