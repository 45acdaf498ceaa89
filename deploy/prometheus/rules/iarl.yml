# Alert rules of the iarl cluster, loaded by Prometheus (rule_files in prometheus.yml), checked by `promtool check
# rules` and unit-tested, each firing and not firing, by `promtool test rules ../tests/iarl_test.yml`
# (tests/test_deploy_monitoring.py, scripts/ci_compose.sh). deploy/README.md ("Alerts") says what to do when each
# fires. Thresholds are for the paper's sizes (10,000-frame iterations); tune them in a copy.
#
# How a run looks from here, and why the rules are written as they are:
# - A finished run's learner exits 0 (`restart: on-failure` leaves it down), so `up{job="iarl-learner"}` turns 0
#   and stays 0 while the actors and the evaluator idle. Nothing may fire then: no rule alerts on the learner
#   target being down, and every rule about training is gated on the learner being up. A crashed learner (non-zero
#   exit) is restarted by Docker at once, so a crash shows as restarts (IarlLearnerRestarting), not as "down".
# - Actor replicas are found by DNS: a stopped replica drops out of discovery, so its `up == 0` never appears.
#   A stopped actor is one that reported frames in the last 30 minutes and now reports none (IarlActorGone); a
#   hung one reports frames that do not grow while the others fly or the learner writes off its grant
#   (IarlActorStalled).
groups:
  - name: iarl-learner
    rules:
      - alert: IarlLearnerStalled
        # zero frames trained for 20 minutes while the learner runs (and has run for 20 minutes: a paper-size
        # first iteration takes minutes); a finished learner has exited and is not "up"
        expr: >-
          up{job="iarl-learner"} == 1
          and changes(iarl_learner_frames[20m]) == 0
          and (time() - process_start_time_seconds{job="iarl-learner"}) > 1200
        for: 5m
        labels: {severity: warning}
        annotations:
          summary: "learner {{ $labels.instance }} trained no frames for 20 minutes"
          description: "No iteration completed: are actors flying (IarlActorStalled, IarlActorGone)? docker compose logs learner"

      - alert: IarlLearnerRestarting
        # a crash (non-zero exit) is restarted by Docker and resumes from the last checkpoint; twice in an hour is
        # a crash loop. One restart (`docker compose restart learner`, an upgrade, one OOM kill) does not fire.
        expr: changes(process_start_time_seconds{job="iarl-learner"}[1h]) >= 2
        labels: {severity: critical}
        annotations:
          summary: "learner {{ $labels.instance }} restarted {{ $value }} times in the last hour"
          description: "docker compose ps -a learner (exit code), docker compose logs --tail 100 learner (the error, or OOM)"

      - alert: IarlCheckpointFailed
        # a checkpoint save failed: a restart now would resume from an older one (or from scratch)
        expr: increase(iarl_learner_checkpoint_failures_total[15m]) > 0
        labels: {severity: critical}
        annotations:
          summary: "learner {{ $labels.instance }} failed to save a checkpoint"
          description: "The learner logs the reason (disk full, permissions of the runs volume): docker compose logs learner | grep -i checkpoint"

      - alert: IarlPolicyLagHigh
        # an actor flies weights more than 2 versions (the learner's --max-lag) behind the learner: the learner
        # drops its chunks as stale (iarl_learner_frames_dropped_total{reason="stale"})
        expr: (scalar(max(iarl_learner_version)) - iarl_actor_weights_version) > 2
        for: 5m
        labels: {severity: warning}
        annotations:
          summary: "actor {{ $labels.actor }} flies weights {{ $value }} versions behind the learner"
          description: "It does not receive the weights broadcast: iarl_rejected_total{kind=\"weights\"} of that actor, its logs, its link to the router"

  - name: iarl-actors
    rules:
      - alert: IarlActorStalled
        # a hung simulated actor: its frames did not grow for 5 minutes while the others flew, or while the
        # learner wrote off a grant (a grant's holder went silent). Idle during an update or after the run: the
        # whole fleet is, and no grant is written off. MAVSDK actors (a drone on the ground or held flies no
        # frames, on purpose) have a spool and are left out.
        expr: >-
          (
            (sum by (actor) (rate(iarl_actor_frames_total[5m])) == 0)
            unless on (actor) iarl_actor_spool_chunks
          )
          and on ()
          (
            sum(rate(iarl_actor_frames_total[5m])) > 0
            or sum(increase(iarl_learner_frames_written_off_total[5m])) > 0
          )
        for: 5m
        labels: {severity: warning}
        annotations:
          summary: "actor {{ $labels.actor }} flew no frames for 10 minutes while the learner was collecting"
          description: "Hung actor or expert: docker compose logs actor | grep '{{ $labels.actor }}'; restart that replica (docker restart <container>)"

      - alert: IarlActorGone
        # an actor that reported frames in the last 30 minutes reports none now, while the learner runs: its
        # replica stopped (DNS discovery has dropped it, so there is no `up == 0` for it). Also after a scale-down,
        # for 30 minutes.
        expr: >-
          (
            group by (actor) (max_over_time(iarl_actor_frames_total[30m]))
            unless group by (actor) (iarl_actor_frames_total)
          )
          and on () group(up{job="iarl-learner"} == 1)
        for: 2m
        labels: {severity: warning}
        annotations:
          summary: "actor {{ $labels.actor }} stopped reporting"
          description: "docker compose ps -a actor (exit code 3: no free login slot; others: docker compose logs actor)"

      - alert: IarlNoActors
        # the learner runs and no actor replica answers at all (none started, or all exited: an actor waits
        # --weights-wait 300 s for its first weights and then exits 0)
        expr: absent(up{job="iarl-actor"} == 1) and on () group(up{job="iarl-learner"} == 1)
        for: 5m
        labels: {severity: critical}
        annotations:
          summary: "the learner runs without any actor"
          description: "docker compose ps -a actor; docker compose up -d --scale actor=N"

      - alert: IarlDroneSpoolGrowing
        # a MAVSDK actor's spool of unacknowledged chunks grew by more than 5 chunks in 10 minutes and holds more
        # than 20, while the learner runs: its chunks or the learner's acks do not get through
        expr: >-
          iarl_actor_spool_chunks > 20
          and delta(iarl_actor_spool_chunks[10m]) > 5
          and on () group(up{job="iarl-learner"} == 1)
        for: 10m
        labels: {severity: warning}
        annotations:
          summary: "drone {{ $labels.actor }} spools chunks the learner does not acknowledge"
          description: "The drone's link to the router, its login, iarl_rejected_total{kind=\"ack\"} on the drone and {kind=\"traj\"} on the learner"

  - name: iarl-training
    rules:
      - alert: IarlInterventionRateRising
        # the latest evaluation's IR (Intervention Aided Test) sits more than 0.1 above the best of the last 2 hours
        # for 30 minutes while the learner trains: IR should fall as the policy learns
        expr: >-
          (iarl_eval_intervention_ratio - min_over_time(iarl_eval_intervention_ratio[2h])) > 0.1
          and on () group(up{job="iarl-learner"} == 1)
        for: 30m
        labels: {severity: warning}
        annotations:
          summary: "intervention rate {{ $value | humanizePercentage }} above its best of the last 2 hours"
          description: "Compare R_NT, KL and beta on the dashboard; the run can resume from an older checkpoint"

      - alert: IarlRejectionsRising
        # messages refused by validation (bad chunks, unknown fields, out of range, ...): a bad actor or an attack
        expr: sum by (job, instance) (rate(iarl_rejected_total[10m])) > 0.1
        for: 10m
        labels: {severity: warning}
        annotations:
          summary: "{{ $labels.job }} {{ $labels.instance }} rejects {{ $value | humanize }} messages/s"
          description: "iarl_rejected_total by kind and reason says which messages; the Grafana dashboard too."

  - name: iarl-targets
    rules:
      - alert: IarlLearnerDown
        # the learner does not answer /metrics and had not trained its budget: a finished learner exits 0 and stays
        # down with iarl_learner_done = 1 in its last scrapes (it lingers --linger s after the end for them); one
        # that died before, or never served /metrics at all, has no such sample
        expr: (up{job="iarl-learner"} == 0) unless on (job, instance) (last_over_time(iarl_learner_done[30d]) == 1)
        for: 2m
        labels: {severity: critical}
        annotations:
          summary: "the learner {{ $labels.instance }} is down before its run is done"
          description: "docker compose ps -a learner; docker compose logs learner"
      - alert: IarlTargetDown
        # the evaluator or the router does not answer /metrics (both run for as long as the cluster does; the
        # learner is left out: it exits when the run is done)
        expr: up{job=~"iarl-evaluator|iarl-router"} == 0
        for: 2m
        labels: {severity: critical}
        annotations:
          summary: "{{ $labels.job }} {{ $labels.instance }} is down"
          description: "docker compose ps -a; docker compose logs evaluator router"
