# Local run: all cores of this machine, keep going past a failing scene, print shell commands.
cores: all
printshellcmds: true
keep-going: true
rerun-incomplete: true
show-failed-logs: true
