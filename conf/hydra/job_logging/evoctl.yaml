# Hydra's default job logging (to stdout and the job's train.log), with train.log opened at its first line
# rather than before the job starts: a job refused in a run's directory (in use, another run's checkpoints)
# logs nothing, so it leaves that run's log as it was. Another hydra/job_logging= replaces all of this.
version: 1
formatters:
  simple:
    format: '[%(asctime)s][%(name)s][%(levelname)s] - %(message)s'
handlers:
  console:
    class: logging.StreamHandler
    formatter: simple
    stream: ext://sys.stdout
  file:
    class: logging.FileHandler
    formatter: simple
    filename: ${hydra.runtime.output_dir}/${hydra.job.name}.log
    delay: true
root:
  level: INFO
  handlers: [console, file]

disable_existing_loggers: false
