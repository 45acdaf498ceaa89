# A CUDA learner: on top of docker-compose.yml. It changes the learner alone; the router, the actors with their
# experts, the evaluator and the secrets service keep the CPU image (iarl:0.1.0, CPU torch) and their settings.
#
#   docker compose -f deploy/docker-compose.yml -f deploy/docker-compose.gpu.yml up -d --build
#
# The learner gets its own image, IARL_CUDA_IMAGE (iarl:0.1.0-cuda), built from the same Dockerfile with a CUDA
# torch: IARL_CUDA_TORCH_INDEX_URL, empty by default, leaves pip at PyPI, whose Linux torch==2.13.0 is a CUDA
# build; set it to one of PyTorch's CUDA indexes (https://download.pytorch.org/whl/cu<XYZ>) to pick the CUDA
# version your driver supports. It trains with --device IARL_CUDA_DEVICE (cuda; IARL_DEVICE is the CPU learner's)
# and reserves IARL_GPU_COUNT (1) NVIDIA GPU. The torch wheels bring their own CUDA runtime; the host needs the
# NVIDIA driver and the NVIDIA Container Toolkit. tests/test_deploy_compose.py checks that the command below is the
# base file's learner command with `--device cuda`, and that no other service changes.
services:
  learner:
    image: ${IARL_CUDA_IMAGE:-iarl:0.1.0-cuda}
    # built here from the Dockerfile, never pulled: no registry holds this tag
    pull_policy: build
    build:
      args:
        TORCH_INDEX_URL: ${IARL_CUDA_TORCH_INDEX_URL:-}
    command:
      - learner
      - --algo
      - ${IARL_ALGO:-iarl}
      - --preset
      - ${IARL_PRESET:-paper}
      - --iteration-frames
      - ${IARL_ITERATION_FRAMES:-10000}
      - --epochs
      - ${IARL_EPOCHS:-20}
      - --total-frames
      - ${IARL_TOTAL_FRAMES:-1000000}
      - --seq-mode
      - ${IARL_SEQ_MODE:-chunk}
      - --device
      - ${IARL_CUDA_DEVICE:-cuda}
      - --threads
      - ${IARL_LEARNER_THREADS:-2}
      - --seed
      - ${IARL_SEED:-0}
      - --run-dir
      - /data/runs/${IARL_RUN:-iarl}
      - --run
      - ${IARL_RUN:-iarl}
      - --connect
      - tcp/router:7447
      - --connect-timeout
      - "60"
      - --metrics-port
      - "9100"
      - --linger
      - "30"
    environment:
      NVIDIA_VISIBLE_DEVICES: ${IARL_GPU_DEVICES:-all}
    deploy:
      resources:
        limits: {cpus: "${IARL_LEARNER_CPUS:-2}", memory: "${IARL_LEARNER_MEMORY:-8g}"}
        reservations:
          devices:
            - driver: nvidia
              count: ${IARL_GPU_COUNT:-1}
              capabilities: [gpu]
