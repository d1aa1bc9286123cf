# skillbus services image (learner, workers, recorder).
#   docker build -f deploy/Dockerfile -t skillbus .
FROM python:3.11-slim
WORKDIR /skillbus
COPY pyproject.toml README.md ./
COPY shared ./shared
COPY services ./services
COPY tasks ./tasks
COPY deploy ./deploy
RUN pip install --no-cache-dir .
ENTRYPOINT ["skillbus"]
