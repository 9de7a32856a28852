# One image for the lab's server processes and Ray nodes (same Python, same Ray, same code:
# Ray needs that of a driver and its workers). Build from the repository root:
#   docker build -f deploy/Dockerfile -t vitamin-server .
FROM python:3.11-slim
RUN useradd --system --uid 990 --home-dir /data vitamin
WORKDIR /opt/vitamin
COPY pyproject.toml README.md ./
COPY shared shared
COPY server server
COPY device device
COPY docs docs
RUN pip install --no-cache-dir '.[server,slam,export,scale]'
USER vitamin
ENV VITAMIN_DATA=/data PYTHONUNBUFFERED=1
EXPOSE 8000
CMD ["vitamin-server", "serve", "--host", "0.0.0.0", "--port", "8000"]
