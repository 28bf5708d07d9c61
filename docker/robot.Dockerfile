# A simulated UR5e robot running the SkillMemo policy against a shared skillmemo-memd.
#   docker build -f docker/robot.Dockerfile -t skillmemo-robot .
# Same install script as the README, with the policy (torch 2.13.0, CPU) and sim extras.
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
RUN EXTRAS=policy,sim bash scripts/setup.sh
ENV PATH=/opt/skillmemo/.venv/bin:$PATH
ENTRYPOINT ["skillmemo-robot"]
CMD ["--help"]
