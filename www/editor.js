// The chassis editor: knobs on the current vehicle's spec (core::demo::chassis), or on a spec
// loaded from a file (TOML, or JSON as `dynadreamer fleet --json` prints a vehicle). "Apply"
// restarts the episode with the edited ground-truth chassis, and θ̂ re-identifies it online;
// with "the last episode's actions", the restart replays them, so only the chassis differs.
// Every value is checked in the worker, as natively; a bad one is named here and nothing else
// changes.

// [field, label, unit, shown from the spec value, back to it, slider range relative to the
// base's value (or absolute), step]
const KNOBS = [
  ['scale', 'scale (geometric similarity)', '×', (v) => v, (v) => v, { lo: 0.5, hi: 2 }, 0.01],
  ['mass', 'mass', 'kg', (v) => v, (v) => v, { rel: [0.3, 3] }, 1],
  ['lf_share', 'CoM position l_f / (l_f + l_r)', '', (v) => v, (v) => v, { lo: 0.3, hi: 0.7 }, 0.005],
  ['cornering', 'tire cornering stiffness', '×', (v) => v, (v) => v, { lo: 0.5, hi: 2 }, 0.01],
  ['delta_max', 'δmax', '°', (v) => v * 180 / Math.PI, (v) => v * Math.PI / 180, { lo: 10, hi: 45 }, 0.5],
];
const THETA_NAMES = ['m', 'I_z', 'l_f', 'l_r', 'C_f', 'C_r', 'δmax'];

export async function setupEditor({ worker, vehicle, initial, onApply }) {
  const $ = (id) => document.getElementById(id);
  const message = $('editor-message');
  const fields = {};
  let base = null; // { original spec, identity edit } the knobs act on
  let custom = initial; // the spec the episodes drive, or null for the fleet vehicle

  const say = (text, bad = false) => {
    message.textContent = text;
    message.classList.toggle('error', bad);
  };

  const table = $('editor-knobs');
  for (const [field, label, unit, , , , step] of KNOBS) {
    const row = table.insertRow();
    row.insertCell().textContent = `${label}${unit ? ` (${unit})` : ''}`;
    const range = document.createElement('input');
    range.type = 'range';
    range.step = String(step);
    const number = document.createElement('input');
    number.type = 'number';
    number.step = String(step);
    number.id = `edit-${field}`;
    range.oninput = () => { number.value = range.value; };
    number.oninput = () => { range.value = number.value; };
    row.insertCell().appendChild(range);
    row.insertCell().appendChild(number);
    fields[field] = { range, number };
  }

  function show(identity, theta) {
    for (const [field, , , toShown, , limits] of KNOBS) {
      const v = toShown(identity[field]);
      const { range, number } = fields[field];
      const [lo, hi] = limits.rel ? limits.rel.map((k) => k * v) : [limits.lo, limits.hi];
      range.min = String(lo); range.max = String(hi);
      range.value = String(v);
      number.value = String(Number(v.toFixed(4)));
    }
    $('editor-theta').textContent = theta.map((v, i) => `${THETA_NAMES[i]} ${v.toPrecision(4)}`).join(', ');
  }

  function edit() {
    return Object.fromEntries(KNOBS.map(([field, , , , fromShown]) => [field, fromShown(Number(fields[field].number.value))]));
  }

  // The knobs from the identity edit of `spec` (a fleet vehicle when null).
  async function load(request, label) {
    const r = await worker.call({ type: 'spec', ...request }, 'spec');
    base = { original: r.original };
    show(r.edit, r.theta);
    $('editor-base').textContent = label ?? r.original.name;
    return r;
  }

  $('editor-apply').onclick = async () => {
    try {
      const r = await worker.call({ type: 'spec', base: base.original, edit: edit() }, 'spec');
      custom = r.spec;
      $('editor-theta').textContent = r.theta.map((v, i) => `${THETA_NAMES[i]} ${v.toPrecision(4)}`).join(', ');
      say(`applied: ${r.spec.name}, driven without randomisation; θ̂ re-identifies it from the restart`);
      const sameActions = $('editor-same-actions').checked;
      window.__stats.editor = { applied: r.spec.name, theta_true: r.theta, same_actions: sameActions };
      await onApply({ sameActions });
    } catch (e) {
      say(e.message, true);
      window.__stats.editor = { refused: e.message };
    }
  };
  $('editor-reset').onclick = async () => {
    custom = null;
    await load({ name: vehicle() });
    say('the fleet vehicle, randomised per episode as in the paper');
    await onApply();
  };
  $('editor-file').onchange = async () => {
    const file = $('editor-file').files[0];
    if (!file) return;
    try {
      const r = await load({ text: await file.text() }, `${file.name}`);
      custom = r.original;
      say(`loaded ${r.original.name} from ${file.name}`);
      await onApply();
    } catch (e) {
      say(`${file.name}: ${e.message}`, true);
    }
  };

  if (initial) {
    try {
      await load({ base: initial }, `${initial.name} (from the link)`);
    } catch (e) {
      say(`the link's spec: ${e.message}`, true);
      custom = null;
      await load({ name: vehicle() });
    }
  } else {
    await load({ name: vehicle() });
  }

  return {
    customSpec: () => custom,
    // Another fleet vehicle was chosen: the knobs start from it, without a custom chassis.
    forget: () => {
      custom = null;
      load({ name: vehicle() }).catch((e) => say(e.message, true));
      say('');
    },
  };
}
