// What a page needs to draw any registered problem (GET /api/v1/problems/{name}): the plane its
// paths are drawn in, axis labels, and whether its goals are sampled.

// The path is drawn in the plane of x and z where the problem has both (the quadrotors), else
// of its first two states; the attitude marks only where the plane is x–z with θ.
export function pathPlane(problem) {
  const names = problem.states.map((v) => v.name);
  const at = (name, fallback) => (names.includes(name) ? names.indexOf(name) : fallback);
  const [ix, iz] = [at('x', 0), at('z', 1)];
  const itheta = names[ix] === 'x' && names[iz] === 'z' ? names.indexOf('theta') : -1;
  return { ix, iz, itheta };
}

export function axisLabel(v) {
  return `${v.name} (${v.unit})`;
}

export function goalsSampled(problem) {
  return problem.goal && problem.goal.kind === 'sampled';
}

// A state inside the problem's initial box to start from when no trajectory is at hand: three
// quarters of the way across each interval, so it is not the box's centre (often the target).
export function boxState(problem) {
  return problem.initial.lower.map((lo, i) => lo + 0.75 * (problem.initial.upper[i] - lo));
}

// A goal from the problem's goal components (interval: its middle; one_of: its first value).
export function boxGoal(problem) {
  return problem.goal.components.map((c) => (c.kind === 'one_of' ? c.values[0] : 0.5 * (c.lower + c.upper)));
}
