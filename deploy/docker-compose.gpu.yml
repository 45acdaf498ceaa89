# A CUDA learner: on top of docker-compose.yml, with an image whose torch is a CUDA build.
#
#   IARL_IMAGE=iarl:0.1.0-cuda IARL_TORCH_INDEX_URL=<a CUDA wheel index of PyTorch> IARL_DEVICE=cuda \
#     docker compose -f deploy/docker-compose.yml -f deploy/docker-compose.gpu.yml up -d --build
#
# The torch wheels bring their own CUDA runtime; the host needs the NVIDIA driver and the NVIDIA Container
# Toolkit. Only the learner gets the GPU; actors, experts and the evaluator stay on the CPU.
services:
  learner:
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
