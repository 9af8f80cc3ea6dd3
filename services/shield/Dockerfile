# Shield service image: python -m services.shield (build from the repository root:
#   docker build -f services/shield/Dockerfile .)
FROM python:3.11-slim
WORKDIR /app
ENV PYTHONUNBUFFERED=1 PYTHONPATH=/app
COPY requirements.txt .
RUN pip install --no-cache-dir -r requirements.txt
COPY shared/ shared/
COPY services/__init__.py services/__init__.py
COPY services/shield/ services/shield/
CMD ["python", "-m", "services.shield"]
