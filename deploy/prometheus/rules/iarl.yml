# Alert rules of the iarl cluster, loaded by Prometheus (rule_files in prometheus.yml) and checked by
# `promtool check rules` (scripts/ci_compose.sh). Thresholds are for the paper's sizes; tune them in a copy.
groups:
  - name: iarl
    rules:
      - alert: IarlLearnerStalled
        # no new weights version for 15 minutes while the learner is up (a paper-size iteration takes minutes)
        expr: up{job="iarl-learner"} == 1 and changes(iarl_learner_version[15m]) == 0
        for: 5m
        labels: {severity: warning}
        annotations:
          summary: "learner {{ $labels.instance }} published no new version for 15 minutes"
          description: "Check the actors' frames and the learner's logs (docker compose logs learner)."

      - alert: IarlActorDown
        expr: up{job=~"iarl-actor|iarl-expert"} == 0
        for: 2m
        labels: {severity: warning}
        annotations:
          summary: "{{ $labels.job }} {{ $labels.instance }} is down"
          description: "An actor or its expert stopped answering /metrics (docker compose ps actor)."

      - alert: IarlTargetDown
        expr: up{job=~"iarl-learner|iarl-evaluator|iarl-router"} == 0
        for: 2m
        labels: {severity: critical}
        annotations:
          summary: "{{ $labels.job }} {{ $labels.instance }} is down"

      - alert: IarlInterventionRateRising
        # IR of the evaluated versions should fall as the policy learns; a rise over the last hour is a regression
        expr: delta(iarl_eval_ir[1h]) > 0.1
        for: 10m
        labels: {severity: warning}
        annotations:
          summary: "intervention rate rose by {{ $value | humanize }} over the last hour"

      - alert: IarlRejectionsRising
        # messages refused by validation (bad chunks, unknown fields, out of range, ...): a bad actor or an attack
        expr: sum by (job, instance) (rate(iarl_rejected_total[10m])) > 0.1
        for: 10m
        labels: {severity: warning}
        annotations:
          summary: "{{ $labels.job }} {{ $labels.instance }} rejects {{ $value | humanize }} messages/s"
          description: "iarl_rejected_total by kind and reason says which messages; the Grafana dashboard too."
