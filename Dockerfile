# CPU image of the pipeline (also the image for Ray cluster nodes, see docs/cluster.md).
# GPU nodes: build with --build-arg TORCH_INDEX=https://download.pytorch.org/whl/cu128
FROM python:3.11-slim-bookworm

ARG TORCH_INDEX=https://download.pytorch.org/whl/cpu
ENV MUJOCO_GL=egl PYOPENGL_PLATFORM=egl PYTHONUNBUFFERED=1

RUN apt-get update \
 && apt-get install -y --no-install-recommends libegl1 libgles2 libgl1 libosmesa6 libgl1-mesa-dri make \
 && rm -rf /var/lib/apt/lists/*

WORKDIR /app
RUN pip install --no-cache-dir torch==2.13.0 --index-url ${TORCH_INDEX}
COPY pyproject.toml README.md ./
COPY datagen ./datagen
COPY meshes ./meshes
COPY labeling ./labeling
COPY training ./training
COPY conf ./conf
COPY checkpoints ./checkpoints
RUN pip install --no-cache-dir -e .

ENTRYPOINT ["python", "-m", "datagen"]
CMD []
