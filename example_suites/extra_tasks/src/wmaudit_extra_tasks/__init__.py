"""Example worldmodel-audit plug-in: two more ManiSkill tasks, their experts and intervention operators."""
