# skillmemo-memd: the memory service alone (no torch, no pybullet).
#   docker build -f docker/memd.Dockerfile -t skillmemo-memd .
# Installs with the same script as the README (scripts/setup.sh), core extras only.
FROM python:3.11-slim
WORKDIR /opt/skillmemo
COPY pyproject.toml README.md ./
COPY protocol protocol
COPY client client
COPY memory_server memory_server
COPY policy_client policy_client
COPY sim_bridge sim_bridge
COPY robot_bridge robot_bridge
COPY study study
COPY scripts scripts
RUN EXTRAS=core bash scripts/setup.sh
ENV PATH=/opt/skillmemo/.venv/bin:$PATH
VOLUME /var/lib/skillmemo
EXPOSE 7447
ENTRYPOINT ["skillmemo-memd"]
CMD ["--data", "/var/lib/skillmemo", "--config", "/run/skillmemo/memd.json5"]
