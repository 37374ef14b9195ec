// Boot the Foxglove Studio App (studio-base 1.48 UMD exports on window) with the
// cmm_ros layout. Progress goes to document.title so a headless run can see it.
(async function boot() {
  const params = new URLSearchParams(window.location.search);
  const layoutUrl = params.get('layout') || 'layout.json';
  const layoutData = await (await fetch(layoutUrl)).json();
  const now = new Date().toISOString();
  const layouts = new Map([['cmm', {
    id: 'cmm', name: 'cmm_ros', permission: 'CREATOR_WRITE',
    baseline: { data: layoutData, savedAt: now }, working: undefined, syncInfo: undefined,
  }]]);
  const layoutStorage = {
    async list() { return Array.from(layouts.values()); },
    async get(_ns, id) { return layouts.get(id); },
    async put(_ns, layout) { layouts.set(layout.id, layout); return layout; },
    async delete(_ns, id) { layouts.delete(id); },
    async importLayouts() {},
    async migrateUnnamespacedLayouts() {},
  };
  const settings = new Map([['telemetry.telemetryEnabled', false],
                            ['telemetry.crashReportingEnabled', false]]);
  const listeners = new Map();
  const appConfiguration = {
    get(key) { return settings.get(key); },
    async set(key, value) {
      settings.set(key, value);
      for (const cb of listeners.get(key) || []) cb(value);
    },
    addChangeListener(key, cb) {
      if (!listeners.has(key)) listeners.set(key, new Set());
      listeners.get(key).add(cb);
    },
    removeChangeListener(key, cb) { listeners.get(key)?.delete(cb); },
  };
  await window.initI18n();
  const dataSources = [new window.McapLocalDataSourceFactory(),
                       new window.RemoteDataSourceFactory()];
  const app = React.createElement(window.App, {
    deepLinks: [window.location.href], dataSources, appConfiguration, layoutStorage,
    extensionLoaders: [], enableLaunchPreferenceScreen: false, enableGlobalCss: true,
  });
  ReactDOM.render(app, document.getElementById('root'));
  document.title = 'cmm_ros: app started';
})().catch((err) => { document.title = 'cmm_ros: boot failed: ' + err; console.error(err); });
